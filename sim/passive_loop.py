"""The library's passive law (:class:`cdsm_casadi.extensions.passive.PassiveController`) in the
Franka torque loop (``DressingConfig(controller="passive")``, issue 23 item 4).

Per 1 ms tick, all twists body (ω, v) as in the library (Pinocchio's LOCAL (v, ω) through
``SWAP``, see :func:`cdsm_casadi.sim.controller.twist_ds_to_local`)::

    F = the law's tick (x, ẋ = J q̇, f, f_c, V; kinetic ½ q̇ᵀ M q̇, delta J Δq, port)   (m, f) body
    τ = Jᵀ F[SWAP] + g(q) + N (K_ns (q_ns − q) − D_ns q̇) + τ_lim,   clipped to ±τ_max

* the DS output handed to the law is the loop's applied desired twist (D(x) f(x), or f with
  fixed damping; with the tracker guard ρ_guard and the twist blend applied): its difference
  from f_c, the variable damping's (D(x) − I) f included, is driven by the tank only;
  f_c = k_NC log_x π(x), V = ½ k_NC |log_x π(x)|²_G, with f and π(x) from the loop's generated C
  evaluator (CurveDS.evaluate in Python would cost ms);
* G = diag(w_rot I₃, I₃) in (ω, v): w_rot = 4/90 makes λ1 G = diag(4, 4, 4, 90, 90, 90), the
  paper's D_c in the library's order, so with λ1 = λ2 = 90 and a full tank the wrench is the
  paper's F = D_c (f − ẋ) (up to the energy budget's ρ);
* the power ports, settled in joint space (:class:`LoopPassiveController`): the kinetic energy is
  the arm's ½ q̇ᵀ M(q) q̇ (Pinocchio's CRBA; ≥ the Cartesian ½ ẋᵀ Λ ẋ), the displacement handed
  to the settling is J_{k−1} (q_k − q_{k−1}) (so the held wrench's settled work is exactly what
  J_{k−1}ᵀ F_{k−1} did), and ``port`` = (τ_{k−1} − J_{k−1}ᵀ F_{k−1})ᵀ Δq − (P_g(q_k) − P_g(q_{k−1})):
  what the null-space posture term, the joint-limit barrier, the torque clipping and the held
  gravity compensation (against gravity's potential P_g) put into the arm. The curve re-fits'
  ΔV are settled by the law itself. Joint friction (the sim's viscous joint damping) and the
  joint stops only remove energy and are not credited.

With these, the storage W = ½ q̇ᵀ M q̇ + κ λ1 V + s changes over a tick by the work of the
external torque, minus what friction and the un-banked damping dissipate, plus the integrator's
error (semi-implicit Euler; :func:`cdsm_casadi.sim.dressing.run_case` measures it per tick when
auditing, see ``DressingConfig.audit``).

The step runs as generated C (:func:`cdsm_casadi.extensions.passive.compiled_step` through
preallocated buffers, ≈ 1 µs a tick) where a compiler exists, else the library's Python tick.
One :class:`LoopPassiveController` per loop: it keeps the previous tick (not thread-safe).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .se3np import SWAP
from cdsm_casadi.core._build import BufferedFunction
from cdsm_casadi.core.codegen_util import CompilerNotFoundError
from cdsm_casadi.core.messages import show
from cdsm_casadi.extensions.passive import (INFO, ISO_UPPER_ARM_ENERGY, PassiveController, TankState,
                                            compiled_step)


@dataclass(frozen=True)
class PassiveSettings:
    """Gains of the passive law in the Franka loop (see the module)."""

    lambda1: float = 90.0            # damping along the desired velocity [N s/m]
    lambda2: float = 90.0            # across it [N s/m] (= λ1: the paper's isotropic D_c)
    rot_weight: float = 4.0 / 90.0   # w_rot of G: λ1 w_rot = the paper's 4 N m s/rad
    tank_max: float = 0.5            # s_max [J]
    tank_init: float = 0.25          # s(0) [J]
    energy_max: float = ISO_UPPER_ARM_ENERGY   # E_max [J] (1.5 J, ISO/TS 15066 upper arm)
    energy_band: float | None = None           # ΔE (default E_max / 5)

    def __post_init__(self):
        for k in ("lambda1", "lambda2", "rot_weight", "tank_max", "energy_max"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"PassiveSettings: {k} must be positive and finite, got {show(v)}")
        if not (np.isfinite(self.tank_init) and 0 <= self.tank_init <= self.tank_max):
            raise ValueError(f"PassiveSettings: tank_init must lie in [0, tank_max], got {show(self.tank_init)}")

    @property
    def metric(self) -> np.ndarray:
        return np.diag([self.rot_weight] * 3 + [1.0] * 3)


_I_DISSIPATED, _I_DRAWN, _I_ENERGY, _I_RHO, _I_BETA = (INFO.index(k) for k in ("dissipated", "drawn", "energy",
                                                                                 "rho", "beta"))


@dataclass(frozen=True)
class TickInfo:
    """What one tick of the loop's law did: ``level`` (s after the tick, J), ``kappa``,
    ``dissipated`` (ẋᵀ D ẋ, W), ``drawn`` (W, > 0 from the tank), ``energy`` (E before the
    tick, J), ``rho`` (the budget's scale), ``beta``, ``port`` (J, the other ports over the last
    tick), ``kinetic`` (½ q̇ᵀ M q̇, J), ``potential`` (V, its λ1-free value)."""

    level: float
    kappa: float
    dissipated: float
    drawn: float
    energy: float
    rho: float
    beta: float
    port: float
    kinetic: float
    potential: float


class LoopPassiveController:
    """The passive law in a joint-space torque loop: the tick of :class:`PassiveController`
    (generated C where a compiler exists) with the power ports measured in joint space (see the
    module). Call :meth:`tick` once per control tick, then :meth:`torque` for the joint torque
    to send (the saturation handled so that the settled work is the work done)."""

    def __init__(self, ds, settings: PassiveSettings, model, compiled: bool = True):
        self.settings = settings
        self.law = PassiveController(ds, settings.lambda1, settings.lambda2, settings.tank_max,
                                     settings.tank_init, energy_max=settings.energy_max,
                                     energy_band=settings.energy_band, metric=settings.metric)
        self.energy_max = self.law.energy_max
        self.k_nc = ds.k_nc
        self.model, self.data = model, model.createData()
        self._G = self.law.metric
        self._fun = None
        if compiled:
            try:
                fun = compiled_step(6)
            except CompilerNotFoundError:
                fun = None
            if fun is not None:
                self._fun = BufferedFunction(fun, fixed={7: self._G, 10: self.law.params})
        self.implementation = "generated C" if self._fun is not None else "Python"
        self._tank = TankState.fresh(settings.tank_init, 6)
        self._prev = None        # (q, J, F, P_g) of the last tick
        self._tau = None
        self._tau_task = None    # c Jᵀ F of the last tick
        self.scale = 1.0         # this tick's saturation scale c of the wrench

    def potential(self, log_to_pi: np.ndarray) -> float:
        """V = ½ k_NC ξᵀ G ξ, ξ = log_x π(x)."""
        return 0.5 * self.k_nc * float(log_to_pi @ (self._G @ log_to_pi))

    def tick(self, q, qdot, J, xdot, f, log_to_pi, dt: float):
        """The wrench (ω-torque, force) body of this tick and its :class:`TickInfo`.
        ``J``: LOCAL (v, ω) Jacobian at q; ``xdot`` = (J q̇)[SWAP]; ``f``: the applied DS
        twist (ω, v); ``log_to_pi``: log_x π(x) (ω, v)."""
        model, data = self.model, self.data
        M = pin.crba(model, data, q)
        # ½ q̇ᵀ M q̇ from the upper triangle Pinocchio fills: q̇ᵀ U q̇ − ½ Σ M_ii q̇_i²
        kinetic = float(qdot @ np.triu(M) @ qdot) - 0.5 * float(np.diagonal(M) @ (qdot * qdot))
        Pg = float(pin.computePotentialEnergy(model, data, q))
        if self._prev is None:
            delta, port = np.zeros(6), 0.0
        else:
            q0, J0, F0, P0 = self._prev
            dq = q - q0
            delta = (J0 @ dq)[SWAP]
            # what the applied torque did beyond the held c Jᵀ F (0 when only the wrench was sent)
            port = (0.0 if self._tau is None else float((self._tau - self._tau_task) @ dq)) - (Pg - P0)
        fc = self.k_nc * log_to_pi
        V = self.potential(log_to_pi)
        if self._fun is not None:
            F, T, info = self._fun(xdot, f, fc, V, self._tank.vector, delta, dt, None, kinetic, port)
            F, T = F.copy(), T.copy()
            T.flags.writeable = False
            self._tank = TankState(float(T[0]), None, T)
            out = TickInfo(float(T[0]), float(T[4]), float(info[_I_DISSIPATED]), float(info[_I_DRAWN]),
                           float(info[_I_ENERGY]), float(info[_I_RHO]), float(info[_I_BETA]), port, kinetic, V)
        else:
            law = _SplitLaw(self.law, f, fc, V)
            F, self._tank, i = law.step(np.zeros(7), xdot, dt, self._tank, kinetic=kinetic, delta=delta, port=port)
            out = TickInfo(self._tank.level, self._tank.kappa, i.dissipated, i.drawn, i.energy, i.rho, i.beta,
                           port, kinetic, V)
        if not np.all(np.isfinite(F)):
            raise FloatingPointError(f"LoopPassiveController: non-finite wrench at q = {show(q)}")
        self._prev = (q.copy(), J.copy(), F, Pg)
        self._tau = None
        self.scale = 1.0
        return F, out

    def torque(self, J: np.ndarray, wrench: np.ndarray, tau_rest: np.ndarray, tau_max: np.ndarray) -> np.ndarray:
        """The joint torque to send: c Jᵀ F + τ_rest within ±τ_max, the wrench scaled by the
        largest c ∈ [0, 1] that fits (its direction kept; τ_rest, the gravity, null-space and
        limit torques, clipped only if it alone exceeds a limit). The held wrench the next tick
        settles is then c F (a clipped damping dissipates less than planned: settling the
        unclipped one would bank dissipation that never happened), and what the clipping of
        τ_rest changed goes into the port like the rest of τ_rest."""
        tau_task = J.T @ wrench[SWAP]
        c = 1.0
        over = (tau_task != 0.0) & (np.abs(tau_task + tau_rest) > tau_max)    # a c + b within ±m, c ≤ 1
        if over.any():
            a, b, m = tau_task[over], tau_rest[over], tau_max[over]
            c = float(min(1.0, np.maximum((np.copysign(m, a) - b) / a, 0.0).min()))
        tau = np.clip(c * tau_task + tau_rest, -tau_max, tau_max)
        if c < 1.0:
            T = self._tank.vector.copy()
            T[5:] *= c                                 # D ẋ, drive, conservative held at c
            T.flags.writeable = False
            self._tank = TankState(self._tank.level, self._tank.x_prev, T)
            q0, J0, F0, P0 = self._prev
            self._prev = (q0, J0, c * F0, P0)
        self.scale = c
        self._tau = tau
        self._tau_task = c * tau_task
        return tau


class _SplitLaw(PassiveController):
    """The library's Python tick with this tick's DS terms given (no DS evaluation, no
    manifold log: the loop passes delta)."""

    def __init__(self, law: PassiveController, f, fc, V):       # a view on ``law``'s settings
        self.__dict__.update(law.__dict__)
        self._terms = (np.asarray(f, dtype=float), fc, V)

    def split(self, x):
        return self._terms
