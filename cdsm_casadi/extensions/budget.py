"""An energy budget for velocity-controlled robots near a person (issue 23, items 2 and 5).

A velocity-controlled robot (a mobile manipulator taking joint and base velocity commands) has no
torque-level tank to draw on: what bounds the energy it can bring into a contact is the speed it
is commanded. :class:`VelocityBudget` turns the ISO/TS 15066 energy limit of a body region into a
scalar ρ ∈ (0, 1] on the commanded twist (ξ ↦ ρ ξ: the direction, hence the path, is kept; only
the speed changes), applied in full near the person and relaxed away from them.

The energy
----------
The relative kinetic energy of a transient contact between the robot's contact point and a body
region (ISO/TS 15066:2016, Annex A.3, the two-body model)::

    E = ½ μ v²,   μ = (1/m_R + 1/m_H)⁻¹   (the reduced mass)

v is the contact point's speed (the person held still; see "Not covered"), m_H the effective mass
of the body region, m_R the robot's effective mass in the direction of motion u = v/|v|, from its
Cartesian inertia Λ at the contact point (Khatib's effective mass, the mass a point force along u
meets)::

    m_R(u) = 1 / (uᵀ (Λ⁻¹)_vv u)

with (Λ⁻¹)_vv the translational block of Λ⁻¹ = J M⁻¹ Jᵀ (for a 6 × 6 Λ in the library's twist
order (ω, v)); a 3 × 3 ``inertia`` is the translational Λ_v = ((J M⁻¹ Jᵀ)_vv)⁻¹ itself. Or a fixed
``robot_mass`` (ISO/TS 15066 A.3's m_R = M/2 + m_L from the moving mass M and the payload m_L).
The mass from Λ is the rigid-body one: right for impacts shorter than the response of the joint
velocity loops; a stiff velocity loop makes the robot feel heavier in a longer contact, and
``robot_mass`` is then the conservative choice.

With ``lever`` r > 0, every point within r of the TCP counts (the rim of a garment ring): the speed
is bounded by s = |v| + r |ω| and, since the direction of the fastest point is then unknown, the
robot's largest effective mass over all directions, 1 / λ_min((Λ⁻¹)_vv), is used.

The numbers (defaults)
----------------------
ISO/TS 15066:2016, Annex A, upper arm and elbow joint, **from memory of the standard's tables;
check your copy before relying on them**:

* Table A.2: maximum permissible transient contact force F = 2 × 150 N = 300 N
  (``extensions.passive.ISO_UPPER_ARM_FORCE``), effective spring constant K = 30 N/mm
  (``ISO_UPPER_ARM_STIFFNESS``); the energy that compresses that spring to F:
  E_max = F² / (2K) = 1.5 J (``ISO_UPPER_ARM_ENERGY``);
* Table A.3: effective mass of the upper arm m_H = 3 kg (:data:`ISO_UPPER_ARM_MASS`; lower arm
  2 kg, hand 0.6 kg, which have their own F and K too: the upper arm is the default region);
* equation (A.6) of Annex A.3: the permissible relative speed v = F / sqrt(μ K), the same as
  ½ μ v² = E_max (:meth:`VelocityBudget.permissible_speed`). For a heavy robot (μ → 3 kg):
  300 / sqrt(3 · 30 000) = 1.0 m/s.

The scale
---------
E_c = ½ μ s² of the commanded twist. Near the person the *applied* energy is a smooth saturation
of the commanded one whose slope is the smoothstep h(u) = 3u² − 2u³
(:func:`cdsm_casadi.extensions.damping.smoothstep`), fading from 1 at E₀ = E_max − ΔE to 0 at
E_max + ΔE::

    sat(E) = E                                  E ≤ E₀
           = E₀ + 2ΔE (w − w³ + w⁴/2)           w = (E − E₀)/(2ΔE) ∈ [0, 1]
           = E_max                              E ≥ E_max + ΔE
    ρ_near = sqrt(sat(E_c) / E_c)              (1 where E_c ≤ E₀, exactly)

so ρ_near² E_c = sat(E_c) ≤ E_max for every command: **the applied energy never exceeds E_max**,
ρ begins to fall before the cap (at E_max − ΔE), the applied speed ρ s is non-decreasing in the
commanded one (commanding faster never moves slower) and ρ_near is non-increasing; sat and ρ_near are C²
in E_c (h is C¹ and vanishes at both ends of the fade), and ρ_near > 0 (a command above the cap is
saturated, not stopped). This differs on purpose from the torque-level budget of
``extensions.passive`` (ρ = h((E_max − E)/ΔE) on the *measured* energy, inside a feedback loop): on
a feed-forward velocity command that rule would stop a robot commanded above the cap instead of
slowing it to the cap.

Only near the person, with d the distance of the TCP to the person's body (e.g.
:func:`distance_to_keypoints`, to the polyline of the arm's keypoints)::

    w(d) = 1 − h((d − radius)/blend),   ρ = 1 − w(d) (1 − ρ_near)

full budget (ρ = ρ_near) within ``radius``, none (ρ = 1: the robot's own velocity limits) beyond
``radius + blend``, C¹ in d in between.

Assumptions and what is not covered
-----------------------------------
* The bound is on the *commanded* twist. A platform that follows its command with a lag (a first
  order lag τ, a zero-order hold) reaches ρ ξ with a delay: while the robot decelerates into the
  radius its actual speed lags the command by ≈ τ |a| (``sim/mobile_dressing.py`` states the
  tolerance it measures against). Enter the radius slowly enough, or make ``blend`` ≥ the speed
  far away times the platform's time constant.
* The person is taken as still (the arm held out to be dressed). A person moving at v_H towards
  the robot adds to the relative speed: lower E_max, or widen the radius.
* Only the TCP (and points within ``lever`` of it) is bounded, not the other links of the robot.

Validation: every parameter finite and positive (``radius`` ≥ 0, 0 < ``energy_band`` ≤
``energy_max``), twists, distances and inertias finite, inertias symmetric positive definite
(``ValueError`` naming the input). Works on numpy arrays, batched over leading axes
(twists (..., 6) or (..., 3), distances (...), inertias (..., 3, 3) or (..., 6, 6)). Thread-safe:
the budget is a frozen dataclass and holds no mutable state.

Layer 6 (extensions): imports core (messages), extensions.damping (smoothstep) and the ISO
constants of extensions.passive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.messages import show
from .damping import smoothstep
from .passive import ISO_UPPER_ARM_ENERGY

__all__ = ["ISO_UPPER_ARM_MASS", "VelocityBudget", "distance_to_keypoints", "effective_mass"]

#: ISO/TS 15066:2016 Table A.3 (from memory, check your copy): effective mass of the upper arm and
#: elbow joint, kg
ISO_UPPER_ARM_MASS = 3.0


def _positive(name, value, allow_zero=False, allow_inf=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"VelocityBudget: {name} must be a number, got {show(value)}") from None
    if math.isnan(v) or (math.isinf(v) and not allow_inf) or v < 0 or (v == 0 and not allow_zero):
        bound = "≥ 0" if allow_zero else "> 0"
        raise ValueError(f"VelocityBudget: {name} must be finite and {bound}, got {show(value)}")
    return v


def _finite_array(who, name, value, last=None):
    a = np.asarray(value, dtype=float)
    if last is not None and (a.ndim < 1 or a.shape[-1] not in last):
        raise ValueError(f"{who}: {name} must have a last axis of {' or '.join(map(str, last))}, "
                         f"got shape {show(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{who}: {name} has non-finite entries: {show(a)}")
    return a


def _translational_mobility(inertia):
    """(Λ⁻¹)_vv (..., 3, 3) of a Cartesian inertia Λ (..., 3, 3) (Λ_v itself) or (..., 6, 6)
    (order (ω, v)); raises ValueError unless Λ is symmetric positive definite."""
    lam = _finite_array("VelocityBudget", "inertia", inertia)
    if lam.ndim < 2 or lam.shape[-1] != lam.shape[-2] or lam.shape[-1] not in (3, 6):
        raise ValueError(f"VelocityBudget: inertia must be (..., 3, 3) or (..., 6, 6), got shape {show(lam.shape)}")
    sym = np.swapaxes(lam, -1, -2)
    scale = np.max(np.abs(lam), axis=(-1, -2), keepdims=True)
    if np.any(np.abs(lam - sym) > 1e-9 * np.maximum(scale, 1e-300)):
        raise ValueError("VelocityBudget: inertia must be symmetric")
    try:
        L = np.linalg.cholesky(0.5 * (lam + sym))
    except np.linalg.LinAlgError:
        raise ValueError("VelocityBudget: inertia must be positive definite") from None
    eye = np.broadcast_to(np.eye(lam.shape[-1]), lam.shape)
    Linv = np.linalg.solve(L, eye)
    inv = np.swapaxes(Linv, -1, -2) @ Linv
    return inv[..., 3:, 3:] if lam.shape[-1] == 6 else inv


def effective_mass(inertia, direction=None):
    """The robot's effective mass [kg] at the contact point: 1 / (uᵀ (Λ⁻¹)_vv u) along the unit
    vector ``direction`` u (..., 3), or its largest over all directions, 1 / λ_min((Λ⁻¹)_vv), when
    ``direction`` is None. ``inertia`` Λ: (..., 6, 6) in the twist order (ω, v), or the
    translational (..., 3, 3). (Module docstring.)"""
    A = _translational_mobility(inertia)
    if direction is None:
        return 1.0 / np.linalg.eigvalsh(A)[..., 0]
    u = _finite_array("effective_mass", "direction", direction, last=(3,))
    n = np.linalg.norm(u, axis=-1)
    if np.any(np.abs(n - 1.0) > 1e-9):
        raise ValueError(f"effective_mass: direction must be a unit vector, got norm {show(n)}")
    return 1.0 / np.einsum("...i,...ij,...j->...", u, A, u)


def distance_to_keypoints(point, keypoints):
    """Distance [m] of ``point`` (..., 3) to the polyline through ``keypoints`` (K, 3) (K ≥ 1:
    the segments shoulder–elbow–wrist of an arm; one keypoint: the distance to it). Lipschitz
    with constant 1 in the point."""
    p = _finite_array("distance_to_keypoints", "point", point, last=(3,))
    k = _finite_array("distance_to_keypoints", "keypoints", keypoints)
    if k.ndim != 2 or k.shape[1] != 3 or k.shape[0] < 1:
        raise ValueError(f"distance_to_keypoints: keypoints must be (K, 3), K ≥ 1, got shape {show(k.shape)}")
    if k.shape[0] == 1:
        return np.linalg.norm(p - k[0], axis=-1)
    a, b = k[:-1], k[1:]                                  # (S, 3)
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    rel = p[..., None, :] - a                             # (..., S, 3)
    t = np.einsum("...sj,sj->...s", rel, ab) / np.where(L2 > 0, L2, 1.0)
    t = np.clip(np.where(L2 > 0, t, 0.0), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.min(np.linalg.norm(p[..., None, :] - closest, axis=-1), axis=-1)


@dataclass(frozen=True)
class VelocityBudget:
    """The relative kinetic energy ½ μ s² of the commanded twist capped at ``energy_max`` near a
    person by a scalar ρ on the twist (module docstring: the energy, the numbers, the scale).

    energy_max : E_max [J] (default ISO/TS 15066 upper arm, 1.5 J)
    human_mass : m_H, the body region's effective mass [kg] (default 3 kg, upper arm)
    robot_mass : a fixed effective mass m_R [kg]; None: from ``inertia`` at every call
    energy_band : ΔE [J], the fade starts at E_max − ΔE (default E_max / 4; 0 < ΔE ≤ E_max)
    radius : full budget within this distance of the person [m]
    blend : relaxed to none over ``[radius, radius + blend]`` [m]
    lever : points within this distance of the TCP count (s = |v| + lever |ω|) [m]
    """

    energy_max: float = ISO_UPPER_ARM_ENERGY
    human_mass: float = ISO_UPPER_ARM_MASS
    robot_mass: float | None = None
    energy_band: float | None = None
    radius: float = 0.3
    blend: float = 0.3
    lever: float = 0.0

    def __post_init__(self):
        _positive("energy_max", self.energy_max)
        _positive("human_mass", self.human_mass)
        if self.robot_mass is not None:
            _positive("robot_mass", self.robot_mass)
        if self.energy_band is not None:
            band = _positive("energy_band", self.energy_band)
            if band > self.energy_max:
                raise ValueError(f"VelocityBudget: energy_band must be ≤ energy_max = {show(self.energy_max)}, "
                                 f"got {show(self.energy_band)}")
        _positive("radius", self.radius, allow_zero=True)
        _positive("blend", self.blend)
        _positive("lever", self.lever, allow_zero=True)

    @property
    def band(self) -> float:
        """ΔE [J]."""
        return 0.25 * self.energy_max if self.energy_band is None else float(self.energy_band)

    # -- the energy ----------------------------------------------------------------------------
    def reduced_mass(self, robot_mass):
        """μ = m_R m_H / (m_R + m_H) [kg] (broadcasts over numpy arrays; m_R = inf gives m_H)."""
        m = np.asarray(robot_mass, dtype=float)
        if np.any(~(m > 0)):
            raise ValueError(f"VelocityBudget.reduced_mass: robot_mass must be > 0, got {show(m)}")
        return 1.0 / (1.0 / m + 1.0 / self.human_mass)

    def permissible_speed(self, robot_mass=None):
        """sqrt(2 E_max / μ) [m/s]: the contact speed at the cap (ISO/TS 15066 A.3's F / sqrt(μ K)
        for E_max = F² / (2 K)). ``robot_mass`` default: the budget's own."""
        m = self.robot_mass if robot_mass is None else robot_mass
        if m is None:
            raise ValueError("VelocityBudget.permissible_speed: needs a robot_mass (none is set)")
        return np.sqrt(2.0 * self.energy_max / self.reduced_mass(m))

    def _speed_and_mass(self, twist, inertia):
        xi = _finite_array("VelocityBudget", "twist", twist, last=(3, 6))
        if xi.shape[-1] == 6:
            w, v = xi[..., :3], xi[..., 3:]
        else:
            w, v = None, xi
        nv = np.linalg.norm(v, axis=-1)
        speed = nv if (w is None or self.lever == 0) else nv + self.lever * np.linalg.norm(w, axis=-1)
        if self.robot_mass is not None:
            if inertia is not None:
                raise ValueError("VelocityBudget: give either robot_mass (the budget's) or inertia, not both")
            return speed, np.full(np.shape(speed), float(self.robot_mass))
        if inertia is None:
            raise ValueError("VelocityBudget: needs the robot's Cartesian inertia (inertia=) or a robot_mass")
        if w is not None and self.lever > 0:
            return speed, np.broadcast_to(effective_mass(inertia), np.shape(speed))
        safe = np.where(nv[..., None] > 0, v, np.array([1.0, 0.0, 0.0]))
        u = safe / np.linalg.norm(safe, axis=-1, keepdims=True)
        return speed, np.broadcast_to(effective_mass(inertia, u), np.shape(speed))

    def energy(self, twist, inertia=None):
        """½ μ s² [J] of ``twist`` ((..., 6) body twist (ω, v), or (..., 3) a linear velocity),
        μ from the budget's ``robot_mass`` or from ``inertia`` Λ (module docstring)."""
        s, m = self._speed_and_mass(twist, inertia)
        return 0.5 * self.reduced_mass(m) * s * s

    def saturate(self, energy):
        """sat(E) [J]: the applied energy for a commanded energy E ≥ 0 (module docstring)."""
        E = np.asarray(energy, dtype=float)
        if np.any(~np.isfinite(E)) or np.any(E < 0):
            raise ValueError(f"VelocityBudget.saturate: energy must be finite and ≥ 0, got {show(E)}")
        dE = self.band
        E0 = self.energy_max - dE
        w = np.clip((E - E0) / (2.0 * dE), 0.0, 1.0)
        return np.where(E <= E0, E, E0 + 2.0 * dE * (w - w ** 3 + 0.5 * w ** 4))

    # -- the scale -----------------------------------------------------------------------------
    def near_weight(self, distance):
        """w(d) ∈ [0, 1]: 1 within ``radius``, 0 beyond ``radius + blend``, C¹ in between."""
        d = _finite_array("VelocityBudget", "distance", distance)
        if np.any(d < 0):
            raise ValueError(f"VelocityBudget: distance must be ≥ 0, got {show(d)}")
        return 1.0 - smoothstep((d - self.radius) / self.blend)

    def energy_scale(self, energy):
        """ρ_near ∈ (0, 1] for a commanded energy E [J]: sqrt(sat(E)/E), 1 where E ≤ E_max − ΔE."""
        E = np.asarray(energy, dtype=float)
        sat = self.saturate(E)
        low = E <= self.energy_max - self.band
        return np.where(low, 1.0, np.sqrt(sat / np.where(low, 1.0, E)))

    def scale(self, twist, distance=0.0, inertia=None):
        """ρ ∈ (0, 1] to multiply ``twist`` by: ρ = 1 − w(d)(1 − ρ_near(E)) (module docstring).
        twist (..., 6) (ω, v) or (..., 3); distance (...) [m] to the person (default 0: the full
        budget); inertia Λ (..., 6, 6) or (..., 3, 3), unless the budget has a robot_mass.
        A float for single inputs, an array for batches."""
        return self.scale_energy(self.energy(twist, inertia), distance)

    def scale_energy(self, energy, distance=0.0):
        """ρ for a commanded energy E [J] (:meth:`energy`) at a distance d [m]: 1 − w(d)(1 − ρ_near(E)).
        The applied energy is then ρ² E (the same direction, the same effective mass)."""
        rho = 1.0 - self.near_weight(distance) * (1.0 - self.energy_scale(energy))
        return float(rho) if np.ndim(rho) == 0 else rho

    def apply(self, twist, distance=0.0, inertia=None):
        """(ρ ξ, ρ): the twist scaled by :meth:`scale`."""
        rho = self.scale(twist, distance, inertia)
        xi = np.asarray(twist, dtype=float)
        return xi * np.asarray(rho)[..., None], rho

