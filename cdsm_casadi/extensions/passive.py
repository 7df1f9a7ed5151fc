"""A passive impedance law around a :class:`~cdsm_casadi.extensions.ds.CurveDS`: an energy tank
(Kronander & Billard, RA-L 2016; Ferraguti, Secchi & Fantuzzi's tanks) and an energy budget.

The law (one tick of a 1 kHz loop, :meth:`PassiveController.step`)
--------------------------------------------------------------------
Tangent coordinates ξ of the DS (ℝⁿ: the vector itself; Lie groups: the body algebra, SE(3)
(ω, v)), with the manifold's constant metric G (⟨ξ, ξ'⟩ = ξᵀ G ξ'; ℝⁿ: I, SE(3): diag(L_c² I, I)).
The DS output is split into

* f_c = k_NC log_x π(x): conservative. For a fixed curve, G f_c = −∇V with
  V(x) = ½ k_NC d²(x, γ) (envelope theorem, where the closest point is unique; the discrete
  balance below settles the exact ΔV and needs no smoothness of V);
* f_r = f − f_c = k_TC ζ(s̃) PT(γ')/T: the non-conservative remainder (no potential).

Wrench (a covector, paired with the twist ẋ as power Fᵀẋ)::

    F = −D ẋ + κ λ1 G f_c + ρ β λ1 G f_r,
    D = λ2 G + (λ1 − λ2) (G w)(G w)ᵀ,   w = f_d / sqrt(|f_d|²_G + ε²),  f_d = κ f_c + ρ f_r

D is λ1 along the desired velocity and λ2 across it (Kronander–Billard's Q diag(λ1, λ2, …) Qᵀ,
here in closed form); as |f_d| → 0 it goes smoothly to λ2 G (no direction needed). With
β = ρ = κ = 1 and |f_d| ≫ ε this is the paper's F = −D (ẋ − f). κ ∈ [0, 1] scales the spring
(1 unless a port's debt had to be paid from it, below).

Energy tank s (≥ 0 up to the discrete-time debt below)::

    ṡ = α P_D − ρ β λ1 z,   P_D = ẋᵀ D ẋ ≥ 0 (dissipated),  z = ẋᵀ G f_r (drawn when z > 0)

with C¹ switches h(u) = smoothstep(clamp(u, 0, 1)) = 3u² − 2u³:

* α = h((s_max − s)/δ) · h((E_max − E)/ΔE): a full tank (or a full energy budget) stops storing;
* β = 1 − g(z) (1 − h(s/δ)), g(z) = h((z + δ_z)/δ_z): β = h(s/δ) whenever z ≥ 0 (drawing),
  so an empty tank (s = 0) draws nothing; β = 1 when z ≤ −δ_z (f_r then *fills* the tank);
* ρ = h((E_max − E)/ΔE), E = ½ ẋᵀ Λ ẋ + λ1 V + s: the energy budget (below).

Discrete time (the tick; the state in between is a :class:`TankState`): the wrench is held
until the next tick, which first *settles* what it really exchanged over the displacement Δ
since (ℝⁿ: x_k − x_{k−1}; Lie groups: log(x_{k−1}⁻¹ x_k); a joint-space loop passes J Δq)::

    s_k' = s_{k−1} + α_{k−1} max(q, 0) + min(q, 0) − drive_{k−1}ᵀ Δ
           − (κ_{k−1} λ1 (V_k − V_{k−1}) + cons_{k−1}ᵀ Δ) − port_{k−1}

q = (D ẋ)_{k−1}ᵀ Δ the damping's dissipation, drive = ρβλ1 G f_r, cons = κλ1 G f_c: the tank
pays exactly the energy the held drive delivered, the zero-order-hold error of the
conservative part and of the damping (a damping that injected energy within a tick, q < 0, is
charged in full), the change of V by a re-fit of the curve between the ticks (V_k is
evaluated on the curve of tick k), and ``port``: what the other power ports put into the robot
(null-space and joint-limit torques, saturation; the caller measures it). Then κ: a debt
(s_k' < 0) is paid from the spring, κ_k = max(0, κ_{k−1} + s_k'/(λ1 V_k)) (at x fixed, lowering
the stiffness moves λ1 Δκ V from the spring into the tank: W is unchanged); otherwise κ
recovers towards 1 by at most ``stiffness_rate`` dt a tick and half the tank; s_k = s_k' −
λ1 (κ_k − κ_{k−1}) V_k, capped at s_max (α stops the storing smoothly before; what a tick's
settling still brings above s_max, e.g. a re-fit that moves the curve closer, is let go: W
only decreases). So the level is ≥ 0 after every tick, unless the spring holds less
than the debt (V_k ≈ 0 or κ = 0): a debt is then kept, never hidden (β = 0 while s ≤ 0; the
dissipation repays it). Then β, α, ρ are computed from s_k, and the guard lowers β for this
tick so that the planned draw dt ρβλ1 z does not exceed s_k + dt α P_D (``info.guard``); what
the guard predicts and what the next tick settles differ by O(dt²), paid as above.

The claim: passivity of F_ext ↦ ẋ
---------------------------------
Storage W = K + κ λ1 V(x) + s ≥ 0, K = ½ ẋᵀ Λ ẋ (or the joint-space ½ q̇ᵀ M q̇ a manipulator
loop passes as ``kinetic``). Assumptions:

1. the robot model Λ ẍ = F + F_ext (Cartesian; for a manipulator Λ(q) ẍ + μ ẋ = … with
   Λ̇ − 2μ skew, which gives the same power balance), the wrench F applied exactly;
2. λ1 and k_NC constant. The curve may change between ticks (a re-fit to a tracked arm): its
   ΔV is a port, settled into the tank when it happens and, beyond what the tank holds, paid
   from the spring through κ (the robot then converges more softly to the moved curve until
   the dissipation has refilled the tank and κ is back at 1; the tracker guard's rate limit
   keeps ΔV small). For a fixed curve V is a function of x alone;
3. the projection π(x) is the closest point (CurveDS: grid + Newton; its error enters V);
4. the ports the law cannot see are measured by the caller and passed as ``port``: the
   null-space and joint-limit torques, the torque saturation (what the applied torque did
   beyond Jᵀ F). The variable damping D(x) of the paper needs no port of its own: handed the
   applied twist D(x) f(x) as f, its difference from f_c (including (D(x) − I) f) is part of
   f_r, which only the tank drives. Joint friction only dissipates (not credited);
5. sampling: the wrench is held over each tick (zero-order hold) and F_ext varies slowly
   against the tick (no velocity reversal within one tick); the kinetic energy changes by the
   work of the held wrenches, (F + F_ext)ᵀ Δ (exact for a rigid body in ℝⁿ and for SE(3)
   translations; O(dt²) a tick for rotations, where Δ is the log of the tick's motion; a joint
   loop with Δ = J Δq: up to its integrator's error, which a test must measure).

Continuous time (κ constant between the ticks; its jumps leave W unchanged):
Ẇ = ẋᵀ F_ext − (1 − α) ẋᵀ D ẋ ≤ ẋᵀ F_ext, hence for every t

    ∫₀ᵗ F_extᵀ ẋ dτ ≥ W(t) − W(0) ≥ −W(0):

the environment can never receive more than the energy stored at the start (kinetic, spring
and tank), whatever F_ext does. Discrete time, with W_k = K_k + κ_k λ1 V(x_k) + s_k (the κ and level that
tick k returns: settled through tick k − 1, and κ's update, which leaves W unchanged), the
settling makes the balance exact:

    W_k − W_0 = Σ_{j<k} F_ext,jᵀ Δ_j − Σ_{j<k} (1 − α_j) max(q_j, 0)  ≤  Σ_{j<k} F_ext,jᵀ Δ_j,

so −Σ F_extᵀ Δ ≤ W_0 − W_k ≤ W_0 + max(0, −s_k): the bound up to rounding, and up to a debt
the spring could not pay (:attr:`TankState.level` shows it).

Energy budget
-------------
E = W (kinetic + spring κλ1V + tank). Without external work E never increases (above). The budget
E_max caps what the controller banks and what the DS drive converts to motion: as E approaches
E_max, α → 0 (dissipation then leaves the system instead of filling the tank, so E decreases)
and ρ → 0 (the drive along the path, f_r, fades; the path is kept: f_c and the damping stay).
With E(0) ≤ E_max, E(t) ≤ E_max + ∫₀ᵗ F_extᵀ ẋ, and what any contact receives is at most E(0).
Λ is the robot's Cartesian inertia (``inertia``, per tick if it varies with the configuration).

Defaults from ISO/TS 15066:2016, Annex A, body model for the upper arm and elbow joint
(Table A.2): maximum permissible quasi-static force 150 N, transient contact ×2 → 300 N,
effective spring constant K = 30 N/mm. Energy to reach the transient force on that spring:
E = F²/(2K) = 300² / (2 · 30 000) J = 1.5 J (:data:`ISO_UPPER_ARM_ENERGY`; the same 1.5 J is
the standard's tabulated transfer-energy limit for that region). These numbers are from memory
of the standard's tables and secondary references; check them against your copy before
relying on them.

Validation: gains λ1, λ2, tank and budget sizes must be positive and finite (``ValueError``),
states finite (``ValueError`` naming the input), dt > 0; the wrench is finite by construction
(``FloatingPointError`` otherwise). Thread-safe: the controller holds no mutable state; the
tank level is passed in and returned.

Generated C: :func:`passive_step_function` is the same law as a CasADi Function (inputs
ẋ, f, f_c, V, the tank vector, Δ, dt, G, kinetic, port, params; :func:`compiled_step` compiles it with the
project's cache). The DS evaluation (f, π) stays the DS's own generated code.

Layer 6 (extensions): beside ds (CurveDS) and damping.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..core._build import compile_cached
from ..core._ops import backend
from ..core.messages import show
from ..geometry.manifolds import Euclidean, LieGroup
from .damping import smoothstep
from .ds import CurveDS

__all__ = ["ISO_UPPER_ARM_FORCE", "ISO_UPPER_ARM_STIFFNESS", "ISO_UPPER_ARM_ENERGY",
           "PassiveController", "TankState", "StepInfo", "passive_step_function", "compiled_step"]

#: ISO/TS 15066:2016 Table A.2, upper arm and elbow joint: transient contact force (2 × 150 N), N
ISO_UPPER_ARM_FORCE = 300.0
#: ISO/TS 15066:2016 Table A.2, upper arm and elbow joint: effective spring constant, N/m (30 N/mm)
ISO_UPPER_ARM_STIFFNESS = 30_000.0
#: E = F² / (2 K) = 1.5 J: the default energy budget E_max
ISO_UPPER_ARM_ENERGY = ISO_UPPER_ARM_FORCE ** 2 / (2.0 * ISO_UPPER_ARM_STIFFNESS)

#: order of the parameter vector of the law (:meth:`PassiveController.params`)
PARAMS = ("lambda1", "lambda2", "tank_max", "tank_band", "z_band", "energy_max", "energy_band",
          "speed_eps", "k_nc", "stiffness_rate")
#: order of the info vector of the generated step
INFO = ("dissipated", "drawn", "alpha", "beta", "rho", "energy", "guard", "settled", "kappa")


def _law(ops, v, f, fc, V, T, delta, dt, G, kinetic, port, p, n):
    """The tick, written once for numpy (1-D vectors) and CasADi (columns); see the module.
    T = (level, has_prev, V_prev, alpha_prev, kappa_prev, D ẋ, drive, conservative) of the last
    tick (3n + 5)."""
    lam1, lam2, smax, dlt, dz, emax, de, eps, knc, krate = (p[i] for i in range(len(PARAMS)))
    level, has, v_prev, a_prev, k_prev = T[0], T[1], T[2], T[3], T[4]
    dmp, drv, cns = (ops.segment(T, 5 + i * n, 5 + (i + 1) * n) for i in range(3))
    # settle the last tick with the energy its held wrench really exchanged over delta, and
    # what the other ports put in (port > 0: injected into the robot)
    q = ops.dot(dmp, delta)                                 # what the damping dissipated
    settle = has * (a_prev * ops.fmax(q, 0.0) + ops.fmin(q, 0.0) - ops.dot(drv, delta)
                    - (lam1 * k_prev * (V - v_prev) + ops.dot(cns, delta)) - port)
    s = level + settle
    # the spring's scale κ: a debt (s < 0) is paid by releasing spring energy (κ down, at x
    # fixed: λ1 Δκ V moves from the spring into the tank, W unchanged); with the tank above 0,
    # κ recovers towards 1 at ≤ krate per second, spending at most half the tank a tick
    spring = lam1 * V
    share = ops.where(s < 0.0, s, 0.5 * s)
    dk = ops.fmin(krate * dt, share / ops.fmax(spring, 1e-300))
    dk = ops.where(spring > 1e-15, dk, ops.where(s >= 0.0, krate * dt, 0.0))
    kappa = ops.fmin(1.0, ops.fmax(0.0, k_prev + dk))
    s = s - spring * (kappa - k_prev)
    s = ops.fmin(s, smax)            # what a full tank cannot take is let go (W only decreases)
    fr = f - fc
    Gv, Gfc, Gfr = ops.matvec(G, v), ops.matvec(G, fc), ops.matvec(G, fr)
    energy = kinetic + kappa * spring + s
    rho = smoothstep((emax - energy) / de)
    fd = kappa * fc + rho * fr
    Gfd = ops.matvec(G, fd)
    Gw = Gfd / ops.sqrt(ops.dot(fd, Gfd) + eps * eps)
    Dv = lam2 * Gv + (lam1 - lam2) * ops.dot(Gw, v) * Gw
    p_d = ops.dot(v, Dv)                                    # ẋᵀ D ẋ ≥ 0
    z = ops.dot(v, Gfr)
    alpha = smoothstep((smax - s) / dlt) * smoothstep((emax - energy) / de)
    g = smoothstep((z + dz) / dz)
    beta = 1.0 - g * (1.0 - smoothstep(s / dlt))
    # the guard: never plan to draw more over this tick than the tank holds after its refill
    avail = ops.fmax(s, 0.0) + dt * alpha * p_d
    want = dt * rho * lam1 * z
    over = want > avail
    beta = ops.where(over, ops.fmin(beta, avail / ops.fmax(want, 1e-300)), beta)
    drive = rho * beta * lam1 * Gfr
    cons = kappa * lam1 * Gfc
    wrench = -Dv + cons + drive
    T_new = ops.concat([ops.stack([s, 1.0 + 0.0 * s, V, alpha, kappa]), Dv, drive, cons])
    flows = (p_d, rho * beta * lam1 * z, alpha, beta, rho, energy, ops.where(over, 1.0, 0.0), settle,
             kappa)
    return wrench, T_new, flows


def _positive(who, name, val):
    if not (isinstance(val, (int, float, np.floating, np.integer)) and math.isfinite(val) and val > 0):
        raise ValueError(f"{who}: {name} must be positive and finite, got {show(val)}")
    return float(val)


def _finite_vector(who, name, val, n):
    a = np.asarray(val, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{who}: {name} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{who}: {name} must be finite, got {show(a)}")
    return a


def _spd(who, name, m, n):
    m = np.asarray(m, dtype=float)
    if m.shape != (n, n) or not np.all(np.isfinite(m)):
        raise ValueError(f"{who}: {name} must be a finite ({n}, {n}) matrix, got shape {m.shape}")
    if not np.allclose(m, m.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(m).max())):
        raise ValueError(f"{who}: {name} must be symmetric")
    if np.linalg.eigvalsh(m).min() <= 0:
        raise ValueError(f"{who}: {name} must be positive definite")
    return m


def tangent_metric(manifold) -> np.ndarray:
    """G with ⟨ξ, ξ'⟩ = ξᵀ G ξ' in the DS's tangent coordinates, for manifolds whose metric is
    constant in them (ℝⁿ, left-invariant Lie groups); ``ValueError`` for the others."""
    if not isinstance(manifold, (Euclidean, LieGroup)):
        raise ValueError(f"PassiveController: {manifold.name} has no constant tangent metric; "
                         "pass metric= (an SPD matrix) if the DS's log is the gradient in it")
    n = int(np.prod(manifold.tangent_shape))
    base = manifold.identity() if isinstance(manifold, LieGroup) else np.zeros(n)
    E = np.eye(n)
    return np.array([[float(manifold.inner(base, E[i], E[j])) for j in range(n)] for i in range(n)])


@dataclass(frozen=True)
class TankState:
    """The tank between two ticks (immutable; :meth:`PassiveController.step` returns a new one).

    ``level``: s (J), settled through the previous tick; ``x_prev``: the previous tick's point
    (None before the first); ``vector``: the C layout (3n + 5,) = (s, has_prev, V_prev, α_prev,
    κ, D ẋ, drive ρβλ1 G f_r, conservative κλ1 G f_c) of the previous tick's held wrench."""

    level: float
    x_prev: np.ndarray | None
    vector: np.ndarray

    @property
    def kappa(self) -> float:
        """κ ∈ [0, 1], the spring's scale in force (1 unless a debt was paid from the spring)."""
        return float(self.vector[4])

    @classmethod
    def fresh(cls, level: float, n: int) -> "TankState":
        """The state before the first tick: s = ``level``, κ = 1, no held wrench."""
        vec = np.zeros(3 * n + 5)
        vec[0], vec[4] = level, 1.0
        vec.flags.writeable = False
        return cls(float(level), None, vec)


@dataclass(frozen=True)
class StepInfo:
    """The power flows of one tick (W) and the switches: ``dissipated`` = ẋᵀ D ẋ, ``drawn`` =
    ρ β λ1 ẋᵀ G f_r (> 0: taken from the tank), ``alpha``, ``beta``, ``rho`` ∈ [0, 1],
    ``energy`` = E = ½ ẋᵀ Λ ẋ + λ1 V + s before the tick, ``potential`` = V (m² units of d²),
    ``guard`` (the guard lowered β this tick), ``settled`` (J: what settling the last tick's
    exchange and the other ports moved into (> 0) or out of the tank), ``kappa`` (κ of this
    tick), ``port`` (J: the other ports' energy charged this tick, as passed), ``f``, ``f_c``
    (DS output, its conservative part)."""

    dissipated: float
    drawn: float
    alpha: float
    beta: float
    rho: float
    energy: float
    potential: float
    guard: bool
    settled: float
    kappa: float
    port: float
    f: np.ndarray
    f_c: np.ndarray


class PassiveController:
    """The passive DS impedance law with an energy tank and an energy budget (see the module).

    Parameters
    ----------
    ds : CurveDS (its ``k_nc`` defines f_c and V)
    lambda1, lambda2 : damping along and across the desired velocity (N s/m in SI units; > 0)
    tank_max : s_max, the tank's capacity (J); tank_init : the initial level (0 ≤ · ≤ tank_max),
        kept as :attr:`tank_init` for the caller's loop
    tank_band : δ, width of the tank's smooth switches (J; default tank_max / 10)
    z_band : δ_z, width of β's switch in z = ẋᵀ G f_r (default 1e-2, (m/s)²)
    energy_max : E_max (J; default :data:`ISO_UPPER_ARM_ENERGY`, 1.5 J);
        energy_band : ΔE, where ρ and α fade (default energy_max / 5)
    inertia : Λ, (n, n) SPD (kg; default I); :meth:`step` takes a per-tick one
    metric : G, (n, n) SPD (default: the manifold's, :func:`tangent_metric`)
    speed_eps : ε of D's smooth fallback as |f| → 0 (default 1e-3, m/s)
    stiffness_rate : how fast κ recovers towards 1 after paying a debt (1/s, default 2; each
        tick spends at most half the tank on it)

    ``tank_max`` must leave room in the budget (tank_max < energy_max), else ``ValueError``.
    """

    def __init__(self, ds: CurveDS, lambda1: float, lambda2: float, tank_max: float, tank_init: float,
                 *, tank_band: float | None = None, z_band: float = 1e-2,
                 energy_max: float = ISO_UPPER_ARM_ENERGY, energy_band: float | None = None,
                 inertia=None, metric=None, speed_eps: float = 1e-3, stiffness_rate: float = 2.0):
        who = "PassiveController"
        if not isinstance(ds, CurveDS):
            raise ValueError(f"{who}: ds must be a CurveDS, got {type(ds).__name__}")
        self.ds = ds
        self.manifold = ds.manifold
        self.n = n = int(np.prod(self.manifold.tangent_shape))
        self.lambda1 = _positive(who, "lambda1", lambda1)
        self.lambda2 = _positive(who, "lambda2", lambda2)
        self.tank_max = _positive(who, "tank_max", tank_max)
        if not (isinstance(tank_init, (int, float, np.floating, np.integer)) and math.isfinite(tank_init)
                and 0 <= tank_init <= self.tank_max):
            raise ValueError(f"{who}: tank_init must lie in [0, tank_max = {show(self.tank_max)}], "
                             f"got {show(tank_init)}")
        self.tank_init = float(tank_init)
        self.tank_band = _positive(who, "tank_band", self.tank_max / 10 if tank_band is None else tank_band)
        self.z_band = _positive(who, "z_band", z_band)
        self.energy_max = _positive(who, "energy_max", energy_max)
        self.energy_band = _positive(who, "energy_band",
                                     self.energy_max / 5 if energy_band is None else energy_band)
        if self.tank_max >= self.energy_max:
            raise ValueError(f"{who}: tank_max ({show(self.tank_max)}) must be below energy_max "
                             f"({show(self.energy_max)})")
        self.speed_eps = _positive(who, "speed_eps", speed_eps)
        self.stiffness_rate = _positive(who, "stiffness_rate", stiffness_rate)
        self.inertia = np.eye(n) if inertia is None else _spd(who, "inertia", inertia, n)
        self.metric = tangent_metric(self.manifold) if metric is None else _spd(who, "metric", metric, n)
        self.inertia.flags.writeable = False
        self.metric.flags.writeable = False

    @property
    def params(self) -> np.ndarray:
        """The law's parameter vector, in the order of :data:`PARAMS`."""
        return np.array([self.lambda1, self.lambda2, self.tank_max, self.tank_band, self.z_band,
                         self.energy_max, self.energy_band, self.speed_eps, self.ds.k_nc,
                         self.stiffness_rate])

    def split(self, x):
        """(f, f_c, V) at x: the DS output, its conservative part k_NC log_x π(x) and
        V = ½ k_NC d²(x, π(x))."""
        e = self.ds.evaluate(x)
        M = self.manifold
        fc = self.ds.k_nc * np.asarray(M.log(x, e["pi"]), dtype=float).reshape(self.n)
        V = 0.5 * self.ds.k_nc * float(M.sq_dist(x, e["pi"]))
        return np.asarray(e["f"], dtype=float).reshape(self.n), fc, V

    def energy(self, x, xdot, tank, inertia=None) -> float:
        """E = W = ½ ẋᵀ Λ ẋ + κ λ1 V(x) + s (J); tank: a level (κ = 1) or a :class:`TankState`
        (its level and κ, as they stand before the next tick's settling)."""
        level, kappa = (tank.level, tank.kappa) if isinstance(tank, TankState) else (tank, 1.0)
        v = _finite_vector("PassiveController.energy", "xdot", xdot, self.n)
        Lam = self.inertia if inertia is None else inertia
        return 0.5 * float(v @ Lam @ v) + kappa * self.lambda1 * self.split(x)[2] + float(level)

    def step(self, x, xdot, dt: float, tank, inertia=None, *, kinetic=None, delta=None, port=0.0):
        """One tick: (wrench (n,), :class:`TankState`, :class:`StepInfo`).

        x : point of the DS's manifold; xdot : (n,) twist in the DS's tangent coordinates
        (SE(3): body (ω, v)); dt : the tick (s, > 0); tank : the :class:`TankState` the previous
        tick returned, or a level s ≥ 0 (J) for the first tick; inertia : Λ of this tick
        (default the constructor's), for the kinetic energy ½ ẋᵀ Λ ẋ of the budget.
        The wrench pairs with xdot as power (wrenchᵀ xdot) and is to be held until the next
        tick, which settles the energy it really exchanged.

        Keywords for a loop that knows more than x and ẋ (a manipulator):

        kinetic : the robot's kinetic energy (J, ≥ 0), e.g. ½ q̇ᵀ M(q) q̇ (≥ ½ ẋᵀ Λ ẋ for a
            redundant arm); default ½ ẋᵀ Λ ẋ.
        delta : the displacement since the previous tick in tangent coordinates (default
            log(x_prev⁻¹ x); a joint-space loop passes J Δq, so that what is settled is exactly
            the work the held joint torque Jᵀ F did).
        port : the energy (J) the other power ports put into the robot over the previous tick
            (null-space and joint-limit torques, torque saturation: Σ (τ_applied − Jᵀ F − g)ᵀ Δq);
            charged to the tank (negative: they dissipated, credited).
        """
        who = "PassiveController.step"
        xa = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(xa)):
            raise ValueError(f"{who}: x must be finite, got {show(xa)}")
        v = _finite_vector(who, "xdot", xdot, self.n)
        if not (isinstance(dt, (int, float, np.floating, np.integer)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"{who}: dt must be positive and finite, got {show(dt)}")
        if not isinstance(tank, TankState) and not (isinstance(tank, (int, float, np.floating, np.integer))
                                                     and math.isfinite(tank) and tank >= 0):
            raise ValueError(f"{who}: tank must be a TankState or a level finite and ≥ 0, got {show(tank)}")
        Lam = self.inertia if inertia is None else _spd(who, "inertia", inertia, self.n)
        if not isinstance(tank, TankState):
            tank = TankState.fresh(tank, self.n)
        if kinetic is None:
            kinetic = 0.5 * float(v @ Lam @ v)
        elif not (isinstance(kinetic, (int, float, np.floating, np.integer)) and math.isfinite(kinetic)
                  and kinetic >= 0):
            raise ValueError(f"{who}: kinetic must be finite and ≥ 0, got {show(kinetic)}")
        if not (isinstance(port, (int, float, np.floating, np.integer)) and math.isfinite(port)):
            raise ValueError(f"{who}: port must be a finite energy (J), got {show(port)}")
        f, fc, V = self.split(xa)
        if delta is not None:
            delta = _finite_vector(who, "delta", delta, self.n)
        elif tank.x_prev is None:
            delta = np.zeros(self.n)
        else:
            delta = np.asarray(self.manifold.log(tank.x_prev, xa), dtype=float).reshape(self.n)
        wrench, T_new, flows = _law(backend(v)[0], v, f, fc, V, tank.vector, delta, float(dt), self.metric,
                                    float(kinetic), float(port), self.params, self.n)
        if not (np.all(np.isfinite(wrench)) and np.all(np.isfinite(T_new))):
            raise FloatingPointError(f"{who}: non-finite wrench at x = {show(xa)} (please report)")
        p_d, drawn, alpha, beta, rho, energy, guard, settled, kappa = (float(q) for q in flows)
        T_new.flags.writeable = False
        xa = xa.copy()
        xa.flags.writeable = False
        return wrench, TankState(float(T_new[0]), xa, T_new), StepInfo(
            p_d, drawn, alpha, beta, rho, energy, V, guard > 0.5, settled, kappa, float(port), f, fc)


def passive_step_function(n: int, name: str = "cdsm_passive_step") -> ca.Function:
    """The tick as a CasADi Function (for generated C):
    (xdot[n], f[n], f_c[n], V, tank[3n+5], delta[n], dt, G[n×n], kinetic, port, params[len(PARAMS)])
    → (wrench[n], tank_next[3n+5], info[len(INFO)]) in the order of :data:`INFO`.

    ``tank``: :attr:`TankState.vector` (first tick: (s, 0, 0, 0, 1, 0, …, 0)); ``delta``: the
    displacement since the previous tick in tangent coordinates (ℝⁿ: x − x_prev; Lie groups:
    log(x_prev⁻¹ x); a joint-space loop: J Δq); f, f_c = k_NC log_x π, V = ½ k_NC d²(x, π) from
    the DS (:meth:`PassiveController.split`); ``kinetic`` the robot's kinetic energy (½ ẋᵀ Λ ẋ
    or ½ q̇ᵀ M q̇); ``port`` the other ports' energy over the previous tick (see
    :meth:`PassiveController.step`)."""
    v, f, fc, delta = (ca.SX.sym(k, n) for k in ("xdot", "f", "f_c", "delta"))
    V, dt, kin, port = ca.SX.sym("V"), ca.SX.sym("dt"), ca.SX.sym("kinetic"), ca.SX.sym("port")
    T = ca.SX.sym("tank", 3 * n + 5)
    G = ca.SX.sym("G", n, n)
    p = ca.SX.sym("params", len(PARAMS))
    ops = backend(v)[0]
    wrench, T_new, flows = _law(ops, v, f, fc, V, T, delta, dt, G, kin, port,
                                [p[i] for i in range(len(PARAMS))], n)
    return ca.Function(name, [v, f, fc, V, T, delta, dt, G, kin, port, p], [wrench, T_new, ca.vertcat(*flows)],
                       ["xdot", "f", "f_c", "V", "tank", "delta", "dt", "G", "kinetic", "port", "params"],
                       ["wrench", "tank_next", "info"])


def compiled_step(n: int) -> ca.Function:
    """:func:`passive_step_function` compiled to C (cached on disk; ``CompilerNotFoundError``
    without a compiler)."""
    fun = passive_step_function(n, f"cdsm_passive_step_{n}")
    return compile_cached([fun], f"cdsm_passive_{n}", flags=("-O2",))[fun.name()]
