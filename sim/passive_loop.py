"""The library's passive law (:class:`cdsm_casadi.extensions.passive.PassiveController`) in the
Franka torque loop (``DressingConfig(controller="passive")``, issue 23 item 4).

Per 1 ms tick, all twists body (ω, v) as in the library (Pinocchio's LOCAL (v, ω) through
``SWAP``, see :func:`cdsm_casadi.sim.controller.twist_ds_to_local`)::

    F = PassiveController.step(x, ẋ, dt, tank, Λ)          (a covector (m, f), body frame)
    τ = Jᵀ F[SWAP] + g(q) + N (K_ns (q_ns − q) − D_ns q̇) + τ_lim,   clipped to ±τ_max

* the DS output handed to the law is the loop's applied desired twist (D(x) f(x), or f with
  fixed damping; with the tracker guard ρ_guard and the twist blend applied), and
  f_c = k_NC log_x π(x), V = ½ k_NC |log_x π(x)|²_G, with f and π(x) from the loop's generated C
  evaluator (:meth:`LoopPassiveController.set_ds`; CurveDS.evaluate in Python would cost ms);
* G = diag(w_rot I₃, I₃) in (ω, v): w_rot = 4/90 makes λ1 G = diag(4, 4, 4, 90, 90, 90), the
  paper's D_c in the library's order, so with λ1 = λ2 = 90 and a full tank the wrench is the
  paper's F = D_c (f − ẋ) (up to the energy budget's ρ);
* Λ = (J M⁻¹ Jᵀ + ε I)⁻¹ the Cartesian inertia at q (Pinocchio's ``computeMinverse``; ε
  regularises near singularities), permuted to (ω, v);
* the tank (:class:`~cdsm_casadi.extensions.passive.TankState`) is carried across the ticks.

The variable damping, the curve re-fits, the null-space and joint-limit torques and the joint
friction are ports the library's balance does not cover (see its module docstring): the re-fit's
ΔV is charged to the tank when it happens, the others are not accounted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from . import se3np
from .se3np import SWAP
from cdsm_casadi.core.messages import show
from cdsm_casadi.extensions.passive import ISO_UPPER_ARM_ENERGY, PassiveController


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
    inertia_reg: float = 1e-4        # ε in (J M⁻¹ Jᵀ + ε I)⁻¹

    def __post_init__(self):
        for k in ("lambda1", "lambda2", "rot_weight", "tank_max", "energy_max", "inertia_reg"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"PassiveSettings: {k} must be positive and finite, got {show(v)}")
        if not (np.isfinite(self.tank_init) and 0 <= self.tank_init <= self.tank_max):
            raise ValueError(f"PassiveSettings: tank_init must lie in [0, tank_max], got {show(self.tank_init)}")

    @property
    def metric(self) -> np.ndarray:
        return np.diag([self.rot_weight] * 3 + [1.0] * 3)


class _PinSE3Log:
    """The one map :meth:`PassiveController.step` needs of its manifold once ``split`` is
    overridden: log(x⁻¹ y) as a body twist (ω, v), by :func:`cdsm_casadi.sim.se3np.log`."""

    @staticmethod
    def log(x, y):
        return se3np.log(x, y)


class LoopPassiveController(PassiveController):
    """:class:`PassiveController` whose DS terms (f, f_c, V) are set per tick by the loop from its
    generated evaluator (:meth:`set_ds`) instead of ``CurveDS.evaluate``."""

    def __init__(self, ds, settings: PassiveSettings):
        super().__init__(ds, settings.lambda1, settings.lambda2, settings.tank_max, settings.tank_init,
                         energy_max=settings.energy_max, energy_band=settings.energy_band,
                         metric=settings.metric)
        self._terms = None
        self.manifold = _PinSE3Log()      # step's log(x_prev⁻¹ x) through Pinocchio (2 µs, not 115)

    def set_ds(self, f: np.ndarray, log_to_pi: np.ndarray) -> None:
        """This tick's DS output f (ω, v) and ξ = log_x π(x): f_c = k_NC ξ, V = ½ k_NC ξᵀ G ξ."""
        k = self.ds.k_nc
        self._terms = (np.asarray(f, dtype=float), k * log_to_pi,
                       0.5 * k * float(log_to_pi @ (self.metric @ log_to_pi)))

    def split(self, x):
        if self._terms is None:
            raise RuntimeError("LoopPassiveController: call set_ds before step")
        return self._terms


def cartesian_inertia(model, data, q: np.ndarray, J_local: np.ndarray, reg: float) -> np.ndarray:
    """Λ = (J M⁻¹ Jᵀ + reg I)⁻¹ in body (ω, v) order, symmetric."""
    Minv = pin.computeMinverse(model, data, q)
    Minv = np.triu(Minv) + np.triu(Minv, 1).T
    lam = np.linalg.inv(J_local @ Minv @ J_local.T + reg * np.eye(6))[np.ix_(SWAP, SWAP)]
    return 0.5 * (lam + lam.T)
