"""The 1 kHz Cartesian impedance torque loop (the paper's ``eq:impedance_control_law``) and the
Panda's forward dynamics.

Control law, all twists in Pinocchio's LOCAL frame of the TCP, ordered (v, ω)::

    τ = Jᵀ D_c (D(x) ẋ_d − ẋ) + g(q) + N (K_ns (q_ns − q) − D_ns q̇) + τ_lim,   clipped to ±τ_max

* ẋ_d = the DS output f(x) from the generated C evaluator. The library's SE(3) tangent vectors
  are body twists (ω, v): ω = R^T ω_world, v = R^T ṗ (``SE3.ambient_to_tangent``). Pinocchio's
  LOCAL frame velocity of the TCP frame is the same body twist ordered (v, ω), so the
  conversion is the block swap ``twist_ds_to_local`` (tested against ``pin.getFrameVelocity``
  and finite differences of ``framesForwardKinematics`` poses).
* J the LOCAL frame Jacobian (6 × 7), ẋ = J q̇, D_c = diag(90, 90, 90, 4, 4, 4) (N s/m for the
  translation rows, N m s/rad for the rotation rows), D(x) the variable damping (a scalar
  times identity for the paper's diagonal schedule, or a (6,) diagonal in (v, ω) order).
* g(q) gravity compensation (``pin.computeGeneralizedGravity``).
* Null space: N = I − Jᵀ (J Jᵀ + λ² I)⁻¹ J, the projector onto torques that produce no TCP
  wrench (the Panda is redundant by one), applied to a joint-space PD towards the posture
  q_ns (the start posture): keeps the elbow where it was instead of drifting with the
  redundancy. λ² regularises near singularities. One 6 × 6 solve per tick (no pinv).
* Joint limits, in the controller: a spring-damper barrier τ_lim pushing out of the band
  ``limit_margin`` inside each limit (not projected: it overrides the task near a limit). In
  the simulator: an inelastic stop (position clamped, velocity into the limit zeroed).
* Torque limits: the command is clipped to the URDF effort limits (87 N m joints 1–4, 12 N m
  joints 5–7).

Dynamics: q̈ = ABA(q, q̇, τ + τ_ext − b q̇) (``pin.aba``; it ignores the URDF damping and all
limits), τ_ext = J_{LWA}ᵀ F_ext for an external wrench F_ext = (force, torque) at the TCP in
world axes, b the joint viscous damping; semi-implicit Euler: q̇ += dt q̈, then q += dt q̇.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .robot import Panda
from .se3np import SWAP, to_se3
from cdsm_casadi.core.messages import show


def twist_ds_to_local(xi: np.ndarray) -> np.ndarray:
    """Library SE(3) body twist (ω, v) → Pinocchio LOCAL frame twist (v, ω)."""
    return np.asarray(xi, dtype=float)[SWAP]


def twist_local_to_ds(nu: np.ndarray) -> np.ndarray:
    """Pinocchio LOCAL frame twist (v, ω) → library body twist (ω, v)."""
    return np.asarray(nu, dtype=float)[SWAP]


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the impedance law (paper values for D_c)."""

    D_c: tuple = (90.0, 90.0, 90.0, 4.0, 4.0, 4.0)   # (v, ω) order
    k_ns: float = 10.0            # null-space posture stiffness [N m/rad]
    d_ns: float = 2.0             # null-space posture damping [N m s/rad]
    ns_reg: float = 1e-4          # λ² in (J Jᵀ + λ² I)⁻¹
    limit_margin: float = 0.15    # joint-limit barrier band [rad]
    k_limit: float = 40.0         # barrier stiffness [N m/rad]
    d_limit: float = 4.0          # barrier damping inside the band [N m s/rad]

    def __post_init__(self):
        if len(self.D_c) != 6 or not all(np.isfinite(d) and d > 0 for d in self.D_c):
            raise ValueError(f"ControllerGains: D_c must be 6 positive numbers, got {show(self.D_c)}")
        for k in ("k_ns", "d_ns", "ns_reg", "limit_margin", "k_limit", "d_limit"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"ControllerGains: {k} must be finite and ≥ 0, got {show(v)}")


class ImpedanceController:
    """τ from the kinematic quantities of one tick (see module doc)."""

    def __init__(self, panda: Panda, gains: ControllerGains = ControllerGains(), q_posture=None):
        self.panda = panda
        self.gains = gains
        self.Dc = np.array(gains.D_c, dtype=float)
        q_posture = panda.q_neutral if q_posture is None else np.asarray(q_posture, dtype=float)
        if q_posture.shape != (7,) or not np.all(np.isfinite(q_posture)):
            raise ValueError("ImpedanceController: q_posture must be a finite (7,) array")
        self.q_posture = q_posture.copy()
        self._I6 = gains.ns_reg * np.eye(6)
        self._I7 = np.eye(7)
        self._lo = panda.q_min + gains.limit_margin
        self._hi = panda.q_max - gains.limit_margin
        self.tau_max = panda.tau_max.copy()

    def task_torque(self, J: np.ndarray, xd_local: np.ndarray, xdot_local: np.ndarray) -> np.ndarray:
        """Jᵀ D_c (ẋ_d − ẋ): the impedance term alone (twists in LOCAL (v, ω))."""
        return J.T @ (self.Dc * (xd_local - xdot_local))

    def secondary_torque(self, J: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Null-space posture term plus the joint-limit barrier."""
        g = self.gains
        N = self._I7 - J.T @ np.linalg.solve(J @ J.T + self._I6, J)
        tau = N @ (g.k_ns * (self.q_posture - q) - g.d_ns * v)
        lo, hi = q < self._lo, q > self._hi
        if lo.any() or hi.any():
            tau = tau + np.where(lo, g.k_limit * (self._lo - q) - g.d_limit * np.minimum(v, 0.0), 0.0) \
                + np.where(hi, g.k_limit * (self._hi - q) - g.d_limit * np.maximum(v, 0.0), 0.0)
        return tau

    def clip(self, tau: np.ndarray) -> np.ndarray:
        return np.clip(tau, -self.tau_max, self.tau_max)


@dataclass
class PandaSim:
    """Forward dynamics of the Panda with joint damping and hard joint stops (see module doc)."""

    panda: Panda
    q: np.ndarray
    v: np.ndarray = None
    dt: float = 1e-3
    joint_damping: float = 0.1          # viscous, N m s/rad
    limit_hits: int = field(default=0)

    def __post_init__(self):
        self.q = np.array(self.q, dtype=float)
        self.v = np.zeros(7) if self.v is None else np.array(self.v, dtype=float)
        if self.q.shape != (7,) or self.v.shape != (7,) or not (np.isfinite(self.q).all() and np.isfinite(self.v).all()):
            raise ValueError("PandaSim: q and v must be finite (7,) arrays")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"PandaSim: dt must be positive, got {show(self.dt)}")
        if np.any(self.q < self.panda.q_min) or np.any(self.q > self.panda.q_max):
            raise ValueError("PandaSim: initial q outside the joint limits")
        self.data = self.panda.model.createData()

    def step(self, tau: np.ndarray) -> np.ndarray:
        """Advance one dt under joint torques ``tau`` (commanded + external); returns q̈."""
        P = self.panda
        a = pin.aba(P.model, self.data, self.q, self.v, tau - self.joint_damping * self.v)
        self.v += self.dt * a
        self.q += self.dt * self.v
        lo, hi = self.q < P.q_min, self.q > P.q_max
        if lo.any() or hi.any():
            self.limit_hits += int(lo.sum() + hi.sum())
            self.q = np.clip(self.q, P.q_min, P.q_max)
            self.v = np.where(lo, np.maximum(self.v, 0.0), np.where(hi, np.minimum(self.v, 0.0), self.v))
        return a


def external_torque(J_local: np.ndarray, R: np.ndarray, wrench_world: np.ndarray) -> np.ndarray:
    """τ_ext = J_LOCALᵀ (Rᵀ f, Rᵀ m) for a wrench (f, m) at the TCP in world axes."""
    w = np.empty(6)
    w[:3] = R.T @ wrench_world[:3]
    w[3:] = R.T @ wrench_world[3:]
    return J_local.T @ w


def solve_ik(panda: Panda, target_pose: np.ndarray, q0=None, iters: int = 500, tol: float = 1e-6,
             k_posture: float = 0.05) -> np.ndarray:
    """Joint angles reaching the TCP pose ``target_pose`` (7,) = (q_wxyz, xyz): damped Gauss–Newton
    on Log(T_tcp⁻¹ T_target) with a small null-space pull towards ``q0`` and joint limits.

    Raises RuntimeError when it does not converge (unreachable pose).
    """
    m, d = panda.model, panda.model.createData()
    q = (panda.q_neutral if q0 is None else np.asarray(q0, dtype=float)).copy()
    q_ref = q.copy()
    T = to_se3(np.asarray(target_pose, dtype=float))
    for _ in range(iters):
        pin.framesForwardKinematics(m, d, q)
        err = pin.log6(d.oMf[panda.tcp].actInv(T)).vector
        if np.linalg.norm(err) < tol:
            return q
        pin.computeJointJacobians(m, d, q)
        J = pin.Jlog6(d.oMf[panda.tcp].actInv(T)) @ pin.getFrameJacobian(m, d, panda.tcp, pin.LOCAL)
        JJt = J @ J.T + 1e-6 * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, err)
        N = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
        q = np.clip(q + dq + k_posture * N @ (q_ref - q), panda.q_min + 1e-3, panda.q_max - 1e-3)
    raise RuntimeError(f"solve_ik: no convergence (residual {np.linalg.norm(err):.3g}) for target {target_pose}")
