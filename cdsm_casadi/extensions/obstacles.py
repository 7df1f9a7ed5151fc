"""Obstacle modulation of the library's DSs on ℝ³, SE(3), S² and SO(3) (issue 24, item 1).

A DS f (``CurveDS``, ``MultiCurveDS``, ``VariableDampingDS``: anything with ``.manifold`` and a
batched ``f(x)``) is reshaped in the tangent space at x so that no trajectory starting outside an
obstacle enters it, after Khansari-Zadeh & Billard (Auton. Robots 2012) and Huber, Billard &
Slotine (RA-L 2019, T-RO 2022), on the manifold itself::

    f_mod(x) = v̄(x) + M(x) (f(x) − v̄(x)) + κ (|f − v̄| + |v̄|) Σ_i a_i ψ_i n_i

The modulation
--------------
Each obstacle i is a *defining function* h_i on the manifold: h_i > 0 outside, 0 on its boundary,
< 0 inside, and a distance (|grad h_i| = 1, in the manifold's metric) near its boundary where the
shape allows it (see the kinds below). Its unit normal is n_i = grad h_i / |grad h_i| in the tangent
space at x, expressed in coordinates that are orthonormal for the manifold's metric (ℝ³ and the
translation of SE(3): the world linear velocity; S²: the ambient tangent vector; SO(3): the body
angular velocity). The published E D E⁻¹ with E = [n, tangent basis], orthonormal in the metric, is
basis-free::

    M_i = λ_t,i I + (λ_n,i − λ_t,i) n_i n_iᵀ,   λ_n,i = 1 − a_i,   λ_t,i = 1 + a_i,
    a_i = w_i ψ(h_i / r_i),   ψ(s) = (1 − s)² on [0, 1], 1 for s < 0, 0 for s > 1

(the tangent basis of the paper is never needed). ψ replaces the paper's 1/Γ: it reaches 1 on the
boundary (λ_n = 0: no normal velocity relative to the obstacle) with slope −2/r_i there (so
λ_n ≈ 2h/r: the approach slows exponentially, not polynomially), and 0 with zero slope at the
*influence distance* r_i, beyond which the DS is left exactly as it is (KZ's 1/Γ modulates
everywhere; a local modulation keeps the curve DS's convergence wherever no obstacle is within
r_i). On S² and SO(3) the graph evaluates ψ and the weights on h̃ = sin h (continued by 2 − sin h
past π/2; r_i < π/2) against sin r_i: the same zero set, normal and influence band, no atan2 (the
clearance output is the exact h). Several obstacles: sum-normalised weights with far obstacles
dropped continuously,

    w_i = (ψ_i / h_i) / Σ_j (ψ_j / h_j)   (h clamped at 1e-12)

— O(K) for K slots, where KZ's Π_{j≠i} h_j / (h_j + h_i) is O(K²), with the properties the
guarantees use: w_i = 1 on obstacle i's boundary (every other h_j > 0), and there every other
a_j = 0; w_i = 1 where i is the only obstacle within its influence distance; continuous where every
h > 0. The product M = M_1 ⋯ M_K is applied in slot order (on a boundary only that obstacle's factor
is not I, so the order does not matter where the guarantee is made). The obstacles' velocities enter as
v̄ = Σ a_i v_i, v_i the velocity of obstacle i's material at x (rigid: v + ω × (p − c); capsules:
the endpoints' velocities interpolated; unions: see :class:`CapsuleUnion`), with its normal part
set to the boundary's true normal speed −∂h_i/∂t / |grad h_i|.

Saddles: behind a convex obstacle, where f(x) points straight into it, M f = 0 on the boundary: a
saddle point of f_mod (Koditschek & Rimon: a smooth field on a sphere world has one per obstacle;
a continuous field cannot avoid it). Its basin is a line, but trajectories near it stall. The
standard fix (a reference / rotation direction, Huber 2019) is a small tangential bias added per
obstacle, ``bias`` β (default 0.2)::

    β a_i (|u| − u·n_i)² / (4|u|) · b_i

with u = f − v̄ (|u| and u·n_i of u before the product), largest when u points straight in and 0 when it points straight out, b_i a
tangent of the boundary: ℝ³: ``bias_axis`` × n_i (circulating about the world vertical by
default); S²: x × n_i (along the disc's boundary circle, never zero); SO(3): the tool axis
circulating about the cone's axis. It is tangent to the boundary, so it cannot break
impenetrability.

Guarantees and their assumptions
--------------------------------
(a) *Impenetrability* (continuous time): a trajectory starting with every h_i > 0 keeps them > 0.
On the boundary of obstacle i, d h_i/dt = grad h_i·(ẋ − v_i) = κ(|u| + |v_i|) ≥ 0 (the modulation
makes the normal part 0, the barrier term — ``barrier`` κ, default 0.1 — makes it outward) and
near it d h_i/dt ≥ −(2/r_i)F_i h_i + κ ψ_i² S, F_i = |f| + 2|v_i|, S = |u| + |v̄|. Assumes: obstacles do
not overlap one another (an overlap makes a concave crease where two boundaries meet and the
weights degenerate; merge touching parts into one :class:`CapsuleUnion`, as KZ 2012 merge
intersecting obstacles) and an obstacle is not squeezed against another or moved faster than the
robot may follow (the point is carried along at the obstacle's normal speed). Not checked at run
time (it needs the obstacles' geometry against one another); :meth:`ObstacleDS.clearance` reports
h.

(a') *Discrete time* x_{k+1} = exp_{x_k}(dt f_mod(x_k, t_k)), obstacles at t_{k+1}: along the step,
h_{k+1} = h_k + dt ḣ_k + ½ dt² ḧ, and ḧ ≥ −A, A the inward normal acceleration of the step's path
relative to the obstacle (from the obstacle's rotation, ≤ |ω_i| S; from SE(3)'s exp, whose
translation turns at the twist's angular rate, ≤ |ω_x| |ṗ|; none from the boundary where h is convex
along the step: convex sets in ℝ³ with the exact distance, discs of radius + influence ≤ π/2 on S²).
With the bound above (ψ² ≥ 0.3 for h ≤ r/4) h_{k+1} ≥ 0 whenever h_k ≥ 0 and

    dt F_i ≤ r_i / 4   and   dt A ≤ 0.6 κ S

(the first a step shorter than the influence band, the second the barrier outrunning the step's
second-order drift). Without the barrier (κ = 0) the second cannot hold: a point held on a boundary
(pressed into it at a saddle, or pushed by a moving obstacle) has h → 0 geometrically while the
O(dt²) drift stays, and it goes inside by ~dt² A (measured: 6 of 9000 bench scenes twice, SO(3)
cones by ≤ 1.7e-5 rad — pressed against a turning cone while sliding along it — and SE(3) saddles
by ≤ 2.5e-6 m; ``tests/test_obstacles.py`` keeps the worst). With κ = 0.1 such a point rests at
h ≈ κ r / 2 instead (≈ 3 mm for r = 8 cm). The conditions are not checked at run time (A needs the
obstacles' and the DS's rates); the bench counts penetrations over 1000s of rollouts at dt = 0.01.
(b) *Continuity*: f_mod is continuous (C¹ where f, the defining functions and their gradients
are, and u ≠ 0: ψ is C¹, the weights are continuous where every h > 0, the barrier is a_i ψ_i
times norms). Where |grad h| = 0 outside an obstacle
(only possible for a union with two parts facing each other across a gap) n is guarded
(finite but not continuous there).
(c) *Convergence*: beyond every influence distance f_mod = f exactly (every added term carries a
factor a_i = 0 there), so a goal outside every r_i-neighbourhood keeps its basin; inside, M is
symmetric positive definite off the boundary, so (M u)·u > 0 wherever u ≠ 0 — but the curve DS is not a gradient field and saddles exist (above),
so convergence is measured, not proved: ``cdsm bench obstacles`` reports the share of scenes that
end stalled (at a saddle or pinned by a moving obstacle). A goal inside an obstacle is unreachable
by construction.

Inside an obstacle (a start inside, or an obstacle that moved onto the point) λ_n = 0: the point
is carried with the obstacle and slides tangentially; leaving is the caller's business.

Generated C: one CasADi graph per manifold and *capacity* (a fixed maximum number of obstacles of
each kind, with an active flag per slot), all poses, sizes and velocities as run-time inputs: new
scenes, moving obstacles and sizes never recompile. The graph is compiled once
(:func:`cdsm_casadi.core._build.compile_cached`, cached on disk) and called through per-thread
buffers, so :class:`ObstacleDS` calls may come from several threads; :meth:`ObstacleDS.update`
replaces the obstacle vector by a new array (never mutated in place).

Layer 6 (extensions): uses the manifolds (layer 1) and the C build (layer 0) only, and wraps any
DS of this layer by its public calls.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar, Sequence

import casadi as ca
import numpy as np

from ..core._build import BufferedFunction, compile_cached
from ..core._ops import backend
from ..core.codegen_util import CompilerNotFoundError
from ..core.messages import show
from ..geometry.manifolds import SE3, SO3, Euclidean, Sphere
from ..geometry.manifolds.lie import quat_exp, quat_mul, quat_rotate, quat_to_matrix

__all__ = ["Ball", "Capsule", "CapsuleUnion", "Box", "Ellipsoid", "GeodesicDisc", "ToolAxisCone",
           "ObstacleDS", "modulation_function", "DEFAULT_CAPACITY"]

#: a squared norm below this is "zero" for the guarded normalisations (only reached inside an
#: obstacle or at points whose modulation weight is 0)
_TINY2 = 1e-24
#: h clamped from below in the weights (keeps ψ_i / h_i finite on a boundary)
_HMIN = 1e-12
#: the value given for an inactive slot's h in the clearance output
FAR = 1e9
#: points per call of the batched graph
BATCH = 128
#: gcc flags of the generated C (those of the compiled DS, :mod:`cdsm_casadi.execution.runtime`)
C_FLAGS = ("-O3", "-fno-math-errno")
#: κ: the barrier's outward normal speed on a boundary, a share of |f − v̄| + |v̄| (see (a'))
DEFAULT_BARRIER = 0.1
#: the settings vector S = (β, bias axis (3,), κ)
N_SETTINGS = 5

def _np_ops():
    return backend(np.zeros(1))[0]


def _ca_ops():
    return backend(ca.SX.sym("z", 1))[0]


def _vec(name, v, n):
    a = np.asarray(v, dtype=float)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite numbers, got shape {a.shape}")
    return a


def _pos(name, v):
    if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {show(v)}")
    return float(v)


def _unit_quat(name, q):
    q = _vec(name, q, 4)
    nq = np.linalg.norm(q)
    if abs(nq - 1.0) > 1e-6:
        raise ValueError(f"{name} must be a unit quaternion (wxyz), |q| = {show(float(nq))}")
    return q / nq


def _unit(name, v):
    v = _vec(name, v, 3)
    nv = np.linalg.norm(v)
    if abs(nv - 1.0) > 1e-6:
        raise ValueError(f"{name} must be a unit vector, |v| = {show(float(nv))}")
    return v / nv


def _rotvec_quat(w):
    """wxyz quaternion of the rotation vector w (numpy)."""
    return np.asarray(quat_exp(_np_ops(), np.asarray(w, dtype=float)))


def _rotate(q, v):
    return np.asarray(quat_rotate(_np_ops(), q, np.asarray(v, dtype=float)))


# ---------------------------------------------------------------------------------------------
# obstacle kinds (numpy side: validation, packing, constant-velocity motion)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Obstacle:
    """Common to every kind: ``influence`` r (the distance, in the manifold's metric, within
    which the obstacle modulates the DS; > 0)."""
    space: ClassVar[str] = ""
    kind: ClassVar[str] = ""

    def _check_influence(self):
        _pos(f"{type(self).__name__}: influence", self.influence)
        if self.space in ("S2", "SO3") and self.influence >= math.pi / 2:
            # the graph's ψ uses sin h (no atan2): its influence band is exact only for r < π/2
            raise ValueError(f"{type(self).__name__}: influence must be < π/2 rad, got {show(self.influence)}")

    def _check_rigid_pose(self):
        """``centre`` (3,), unit ``wxyz``, ``velocity`` and ``angular_velocity`` (3,) of a rigidly
        moving ℝ³ obstacle (:class:`Ellipsoid`, :class:`Box`), checked and stored as arrays."""
        n = type(self).__name__
        object.__setattr__(self, "centre", _vec(f"{n}: centre", self.centre, 3))
        object.__setattr__(self, "wxyz", _unit_quat(f"{n}: wxyz", self.wxyz))
        object.__setattr__(self, "velocity", _vec(f"{n}: velocity", self.velocity, 3))
        object.__setattr__(self, "angular_velocity", _vec(f"{n}: angular_velocity", self.angular_velocity, 3))

    def _moved_rigidly(self, t: float):
        """The obstacle after moving for t seconds at its constant velocities."""
        q = np.asarray(quat_mul(_np_ops(), _rotvec_quat(self.angular_velocity * t), self.wxyz))
        return replace(self, centre=self.centre + t * self.velocity, wxyz=q / np.linalg.norm(q))


@dataclass(frozen=True)
class Ellipsoid(_Obstacle):
    """An ellipsoid in ℝ³ (or the translation of SE(3)): ``centre`` (3,), ``semi_axes`` (3,) > 0
    along the axes of the rotation ``wxyz``, moving rigidly with ``velocity`` (3,) and angular
    velocity ``angular_velocity`` (3,, world frame, about the centre).

    h(p) = |q| (1 − 1/|A⁻¹q|), q = Rᵀ(p − c): the distance from p to the surface along the ray from
    the centre (Huber 2019's radial distance for star-shaped obstacles; 0 exactly on the surface,
    ≥ the Euclidean distance outside, equal to it for a ball). Its gradient is parallel to the
    surface normal on the surface, which is all the modulation needs there.
    """
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    semi_axes: np.ndarray = field(default_factory=lambda: np.ones(3))
    wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    influence: float = 0.1
    space: ClassVar[str] = "R3"
    kind: ClassVar[str] = "ellipsoid"

    def __post_init__(self):
        self._check_rigid_pose()
        ax = _vec("Ellipsoid: semi_axes", self.semi_axes, 3)
        if np.any(ax <= 0):
            raise ValueError(f"Ellipsoid: semi_axes must be positive, got {show(ax)}")
        object.__setattr__(self, "semi_axes", ax)
        self._check_influence()

    def row(self):
        return np.concatenate([[1.0, self.influence], self.centre, self.wxyz, self.semi_axes,
                               self.velocity, self.angular_velocity])

    moved = _Obstacle._moved_rigidly


def Ball(centre, radius, velocity=(0.0, 0.0, 0.0), influence=0.1):
    """A ball in ℝ³ (an :class:`Ellipsoid` with equal semi-axes: h is the exact distance)."""
    r = _pos("Ball: radius", radius)
    return Ellipsoid(centre=centre, semi_axes=np.full(3, r), velocity=velocity, influence=influence)


@dataclass(frozen=True)
class Box(_Obstacle):
    """A box in ℝ³: ``centre``, ``half_extents`` (3,) ≥ 0 along the axes of ``wxyz``, corners and
    edges rounded by ``rounding`` ρ ≥ 0 (the Minkowski sum of the box and a ball of radius ρ; its
    outer half extents are half_extents + ρ; ρ = 0 is the exact box). h is the exact Euclidean
    distance (C¹ outside, since the set is convex). Moves rigidly like :class:`Ellipsoid`.
    """
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half_extents: np.ndarray = field(default_factory=lambda: np.ones(3))
    rounding: float = 0.0
    wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    influence: float = 0.1
    space: ClassVar[str] = "R3"
    kind: ClassVar[str] = "box"

    def __post_init__(self):
        self._check_rigid_pose()
        e = _vec("Box: half_extents", self.half_extents, 3)
        rho = float(self.rounding)
        if np.any(e < 0) or not (math.isfinite(rho) and rho >= 0) or (np.all(e == 0) and rho == 0):
            raise ValueError(f"Box: half_extents and rounding must be ≥ 0 and not all 0, got "
                             f"{show(e)}, {show(rho)}")
        object.__setattr__(self, "half_extents", e)
        object.__setattr__(self, "rounding", rho)
        self._check_influence()

    def row(self):
        return np.concatenate([[1.0, self.influence], self.centre, self.wxyz, self.half_extents,
                               [self.rounding], self.velocity, self.angular_velocity])

    moved = _Obstacle._moved_rigidly


@dataclass(frozen=True)
class CapsuleUnion(_Obstacle):
    """A union of capsules in ℝ³ (a person's arm and torso from tracked keypoints): capsule k is
    the set within ``radii[k]`` of the segment ``starts[k]``–``ends[k]``, whose endpoints move with
    ``start_velocities[k]``, ``end_velocities[k]`` (the keypoints' velocities; a segment moving
    affinely, so the velocity of the segment's point at parameter t is interpolated).

    One obstacle, h = the smooth minimum of the capsules' exact distances,
    h = m − τ log Σ exp(−(h_k − m)/τ), m = min h_k, τ = ``smoothing`` (default: a tenth of the
    smallest radius): min h_k − τ log K ≤ h ≤ min h_k, so h > 0 only outside the union (the union
    is grown by at most τ log K where parts meet: conservative), and it is smooth across the
    creases where parts meet, which separate obstacles would not be (their KZ weights degenerate
    where two boundaries meet). One capsule: h is its exact distance. Its velocity at p is the
    softmin-weighted capsules' velocities, with the normal part set to the exact −∂h/∂t.
    Parts that face each other across a gap narrower than 2·influence give grad h = 0 midway (the
    concave-obstacle limitation): keep unions to chains that touch (an arm), and separate bodies
    (torso and a far hand) as separate obstacles.
    """
    starts: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    ends: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    radii: np.ndarray = field(default_factory=lambda: np.full(1, 0.05))
    start_velocities: np.ndarray | None = None
    end_velocities: np.ndarray | None = None
    smoothing: float | None = None
    influence: float = 0.1
    space: ClassVar[str] = "R3"
    kind: ClassVar[str] = "capsules"

    def __post_init__(self):
        a = np.asarray(self.starts, dtype=float)
        b = np.asarray(self.ends, dtype=float)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape or a.shape[0] < 1:
            raise ValueError(f"CapsuleUnion: starts and ends must be (K, 3) with K ≥ 1, got {a.shape} and {b.shape}")
        K = a.shape[0]
        r = np.broadcast_to(np.asarray(self.radii, dtype=float), (K,)).copy()
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(r)) and np.all(r > 0)):
            raise ValueError("CapsuleUnion: keypoints must be finite and radii positive")
        vels = []
        for name, v in (("start_velocities", self.start_velocities), ("end_velocities", self.end_velocities)):
            v = np.zeros((K, 3)) if v is None else np.asarray(v, dtype=float)
            if v.shape != (K, 3) or not np.all(np.isfinite(v)):
                raise ValueError(f"CapsuleUnion: {name} must be ({K}, 3) finite, got {v.shape}")
            vels.append(v)
        tau = 0.1 * float(r.min()) if self.smoothing is None else float(self.smoothing)
        if not (math.isfinite(tau) and tau > 0):
            raise ValueError(f"CapsuleUnion: smoothing must be positive, got {show(tau)}")
        for k, v in (("starts", a), ("ends", b), ("radii", r), ("start_velocities", vels[0]),
                     ("end_velocities", vels[1]), ("smoothing", tau)):
            object.__setattr__(self, k, v)
        self._check_influence()

    @classmethod
    def from_keypoints(cls, points, radius, edges=None, velocities=None, influence: float = 0.1,
                       smoothing: float | None = None):
        """Capsules between keypoints: ``points`` (P, 3) (e.g. shoulder, elbow, wrist), ``edges``
        a list of index pairs (default: the chain 0–1, 1–2, …), ``radius`` one number or one per
        edge, ``velocities`` (P, 3) the keypoints' velocities (default 0).

        An arm and torso from a tracker::

            arm = CapsuleUnion.from_keypoints([shoulder, elbow, wrist], [0.06, 0.05])
            torso = CapsuleUnion.from_keypoints([neck, pelvis], 0.16)   # or one union with
            body = CapsuleUnion.from_keypoints([pelvis, neck, shoulder, elbow, wrist],
                                               [0.16, 0.07, 0.06, 0.05])   # the chain through the shoulder
        """
        P = np.asarray(points, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 1:
            raise ValueError(f"CapsuleUnion.from_keypoints: points must be (P, 3), got {P.shape}")
        if edges is None:
            edges = [(i, i + 1) for i in range(P.shape[0] - 1)] or [(0, 0)]
        E = np.asarray(edges, dtype=int)
        if E.ndim != 2 or E.shape[1] != 2 or E.size == 0 or E.min() < 0 or E.max() >= P.shape[0]:
            raise ValueError(f"CapsuleUnion.from_keypoints: edges must be index pairs into {P.shape[0]} points")
        V = np.zeros_like(P) if velocities is None else np.asarray(velocities, dtype=float)
        if V.shape != P.shape:
            raise ValueError(f"CapsuleUnion.from_keypoints: velocities must be {P.shape}, got {V.shape}")
        r = np.asarray(radius, dtype=float)
        if r.ndim and r.shape != (E.shape[0],):
            raise ValueError(f"CapsuleUnion.from_keypoints: radius must be one number or {E.shape[0]}")
        return cls(P[E[:, 0]], P[E[:, 1]], np.broadcast_to(r, (E.shape[0],)), V[E[:, 0]], V[E[:, 1]],
                   smoothing, influence)

    @property
    def n_capsules(self) -> int:
        return self.starts.shape[0]

    def row(self, k_max: int):
        K = self.n_capsules
        if K > k_max:
            raise ValueError(f"CapsuleUnion: {K} capsules, more than the capacity's {k_max} per union")
        caps = np.zeros((k_max, 14))
        caps[:, 1:4] = caps[:, 4:7] = 1e3          # inactive: a far, valid capsule
        caps[:, 7] = 1.0
        caps[:K, 0] = 1.0
        caps[:K, 1:4], caps[:K, 4:7], caps[:K, 7] = self.starts, self.ends, self.radii
        caps[:K, 8:11], caps[:K, 11:14] = self.start_velocities, self.end_velocities
        return np.concatenate([[1.0, self.influence, self.smoothing], caps.ravel()])

    def moved(self, t: float):
        return replace(self, starts=self.starts + t * self.start_velocities,
                       ends=self.ends + t * self.end_velocities)


def Capsule(start, end, radius, start_velocity=(0.0, 0.0, 0.0), end_velocity=None, influence=0.1):
    """One capsule (a :class:`CapsuleUnion` of one: h is its exact distance); ``end_velocity``
    defaults to ``start_velocity`` (a translating capsule)."""
    sv = np.asarray(start_velocity, dtype=float)
    ev = sv if end_velocity is None else np.asarray(end_velocity, dtype=float)
    return CapsuleUnion(np.atleast_2d(start), np.atleast_2d(end), np.atleast_1d(radius),
                        np.atleast_2d(sv), np.atleast_2d(ev), None, influence)


@dataclass(frozen=True)
class GeodesicDisc(_Obstacle):
    """A keep-out disc on S²: the points within geodesic distance ``radius`` (rad, < π) of the
    unit vector ``centre``; h(x) = d_S²(x, centre) − radius, the sphere's own distance to the
    disc (exact). It moves by the rotation of the sphere with world angular velocity
    ``angular_velocity`` (the disc's material velocity at x is ω × x)."""
    centre: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 1]))
    radius: float = 0.2
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    influence: float = 0.2
    space: ClassVar[str] = "S2"
    kind: ClassVar[str] = "disc"

    def __post_init__(self):
        object.__setattr__(self, "centre", _unit("GeodesicDisc: centre", self.centre))
        r = _pos("GeodesicDisc: radius", self.radius)
        if r + self.influence >= math.pi:
            raise ValueError(f"GeodesicDisc: radius + influence must be < π, got {show(r + self.influence)}")
        object.__setattr__(self, "angular_velocity", _vec("GeodesicDisc: angular_velocity", self.angular_velocity, 3))
        self._check_influence()

    def row(self):
        return np.concatenate([[1.0, self.influence], self.centre, [self.radius], self.angular_velocity,
                               [math.cos(self.radius), math.sin(self.radius)]])

    def moved(self, t: float):
        return replace(self, centre=_rotate(_rotvec_quat(self.angular_velocity * t), self.centre))


@dataclass(frozen=True)
class ToolAxisCone(_Obstacle):
    """A keep-out region on SO(3) defined by the tool axis z = R e_z (the body z axis in the world)
    and a world ``axis`` a (unit):

    * ``keep_within=True`` ("never tip the cup more than 30°": ``ToolAxisCone([0, 0, 1], 30°,
      keep_within=True)``): the forbidden set is angle(z, a) > ``angle``, h = angle − ∠(z, a);
    * ``keep_within=False``: the forbidden set is the cone angle(z, a) < ``angle`` around a
      forbidden direction, h = ∠(z, a) − angle.

    |h| is SO(3)'s own geodesic distance (the rotation angle, this library's metric) from R to the
    boundary set {R : ∠(R e_z, a) = angle}: the shortest rotation that moves z by an angle δ
    towards a is a rotation by δ about z × a. The cone's axis turns with world angular velocity
    ``angular_velocity`` (the region's velocity at R, in body coordinates, is Rᵀω). ``angle``
    + influence < π (keep out) or ``angle`` > influence (keep within): the guarded axis direction
    never falls in the influence band.
    """
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 1]))
    angle: float = math.radians(30)
    keep_within: bool = True
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    influence: float = 0.2
    space: ClassVar[str] = "SO3"
    kind: ClassVar[str] = "cone"

    def __post_init__(self):
        object.__setattr__(self, "axis", _unit("ToolAxisCone: axis", self.axis))
        a = _pos("ToolAxisCone: angle", self.angle)
        self._check_influence()
        if a >= math.pi or (self.keep_within and a <= self.influence) or \
                (not self.keep_within and a + self.influence >= math.pi):
            raise ValueError(f"ToolAxisCone: angle {show(a)} rad does not leave the influence band "
                             f"({show(self.influence)}) inside (0, π)")
        object.__setattr__(self, "angular_velocity", _vec("ToolAxisCone: angular_velocity", self.angular_velocity, 3))

    def row(self):
        return np.concatenate([[1.0, self.influence], self.axis, [self.angle],
                               [-1.0 if self.keep_within else 1.0], self.angular_velocity,
                               [math.cos(self.angle), math.sin(self.angle)]])

    def moved(self, t: float):
        return replace(self, axis=_rotate(_rotvec_quat(self.angular_velocity * t), self.axis))


#: kinds per obstacle space, in slot order: (kind, row size or None for unions)
KINDS = {"R3": (("ellipsoid", 18), ("box", 19), ("capsules", None)),
         "S2": (("disc", 11),), "SO3": (("cone", 12),)}
#: default slots per kind (unions: (unions, capsules per union)): the graph's fixed size
DEFAULT_CAPACITY = {"R3": {"ellipsoid": 10, "box": 2, "capsules": (2, 6)},
                    "S2": {"disc": 10}, "SO3": {"cone": 10}}
#: a valid row for an inactive slot (far away, zero velocity: finite everywhere)
_INACTIVE = {
    "ellipsoid": np.concatenate([[0.0, 1.0], [1e3] * 3, [1.0, 0, 0, 0], [1.0] * 3, [0.0] * 6]),
    "box": np.concatenate([[0.0, 1.0], [1e3] * 3, [1.0, 0, 0, 0], [1.0] * 3, [0.0], [0.0] * 6]),
    "disc": np.array([0.0, 0.1, 0, 0, 1, 0.1, 0, 0, 0, math.cos(0.1), math.sin(0.1)]),
    "cone": np.array([0.0, 0.1, 0, 0, 1, 1.0, 1.0, 0, 0, 0, math.cos(1.0), math.sin(1.0)]),
}


def space_of(manifold) -> str:
    """The obstacle space of a manifold: "R3" (Euclidean(3), SE3), "S2", "SO3"."""
    if isinstance(manifold, SE3) or (isinstance(manifold, Euclidean) and manifold.n == 3):
        return "R3"
    if isinstance(manifold, Sphere) and manifold.n == 2:
        return "S2"
    if isinstance(manifold, SO3):
        return "SO3"
    raise ValueError(f"ObstacleDS: no obstacles on {manifold.name} (Euclidean(3), SE3, Sphere(2), SO3)")


def _norm_capacity(space, capacity):
    cap = dict(DEFAULT_CAPACITY[space])
    for k, v in (capacity or {}).items():
        if k not in cap:
            raise ValueError(f"ObstacleDS: capacity kind {show(k)} is not one of {show(sorted(cap))} for {space}")
        if k == "capsules":
            if not (isinstance(v, tuple) and len(v) == 2 and all(isinstance(i, int) and i >= 0 for i in v)):
                raise ValueError("ObstacleDS: capacity['capsules'] must be (unions, capsules per union)")
        elif not (isinstance(v, int) and v >= 0):
            raise ValueError(f"ObstacleDS: capacity[{show(k)}] must be a count ≥ 0, got {show(v)}")
        cap[k] = v
    return cap


def _row_size(kind, size, cap):
    if kind == "capsules":
        return 3 + 14 * cap["capsules"][1]
    return size


def _slots(space, cap):
    """[(kind, slot count, row size)] in slot order."""
    out = []
    for kind, size in KINDS[space]:
        n = cap[kind][0] if kind == "capsules" else cap[kind]
        out.append((kind, n, _row_size(kind, size, cap)))
    return out


def pack(space: str, capacity: dict, obstacles: Sequence) -> np.ndarray:
    """The run-time obstacle vector Θ of a scene (active slots first per kind, the rest inactive)."""
    cap = _norm_capacity(space, capacity)
    by_kind: dict = {}
    for o in obstacles:
        if not isinstance(o, _Obstacle):
            raise ValueError(f"ObstacleDS: an obstacle must be one of the kinds of this module, got {type(o).__name__}")
        if o.space != space:
            raise ValueError(f"ObstacleDS: a {type(o).__name__} lives on {o.space}, this DS on {space}")
        by_kind.setdefault(o.kind, []).append(o)
    parts = []
    for kind, n, size in _slots(space, cap):
        objs = by_kind.get(kind, [])
        if len(objs) > n:
            raise ValueError(f"ObstacleDS: {len(objs)} obstacles of kind {show(kind)}, capacity {n} "
                             f"(pass capacity= at construction)")
        for k in range(n):
            if k < len(objs):
                parts.append(objs[k].row(cap["capsules"][1]) if kind == "capsules" else objs[k].row())
            elif kind == "capsules":
                r = CapsuleUnion(np.full((1, 3), 1e3), np.full((1, 3), 1e3), 1.0).row(cap["capsules"][1])
                r[0] = 0.0
                parts.append(r)
            else:
                parts.append(_INACTIVE[kind].copy())
    # the graph takes 1/r (S², SO(3): 1/sin r, see _closed_form): a product per slot, not a division
    for r in parts:
        r[1] = 1.0 / (math.sin(r[1]) if space in ("S2", "SO3") else r[1])
    return np.concatenate(parts) if parts else np.zeros(0)


# ---------------------------------------------------------------------------------------------
# the symbolic part: defining functions and the modulation graph
# ---------------------------------------------------------------------------------------------
def _gnorm(v):
    """|v|, floored at √_TINY2 (reached only where the value does not matter: see _TINY2)."""
    return ca.sqrt(ca.fmax(ca.dot(v, v), _TINY2))


def _rotmat(q):
    return quat_to_matrix(_ca_ops(), q)


def _kind_function(kind, row_size):
    """Function (p, θ) → (h, grad h, v): a defining function in the obstacle space's coordinates
    (p: position (3) for R3, unit vector for S2, quaternion for SO3; grad and v in the tangent
    coordinates: world linear / ambient / body angular velocity)."""
    th = ca.SX.sym("th", row_size)
    if kind in ("ellipsoid", "box"):
        p = ca.SX.sym("p", 3)
        c, q = th[2:5], th[5:9]
        R = _rotmat(q)
        ql = R.T @ (p - c)
        if kind == "ellipsoid":
            ax = th[9:12]
            h = _gnorm(ql) * (1.0 - 1.0 / _gnorm(ql / ax))
            v, w = th[12:15], th[15:18]
        else:
            e, rho = th[9:12], th[12]
            d = ca.fmax(ca.fabs(ql) - e, 0.0)
            h = _gnorm(d) - rho
            v, w = th[13:16], th[16:19]
        g = ca.gradient(h, p)
        vel = v + ca.cross(w, p - c)
        dhdt = -ca.dot(g, vel)
    elif kind == "capsules":
        p = ca.SX.sym("p", 3)
        K = (row_size - 3) // 14
        tau = th[2]
        hs, vs, ons = [], [], []
        for k in range(K):
            r = th[3 + 14 * k: 3 + 14 * (k + 1)]
            a, b, rad, va, vb = r[1:4], r[4:7], r[7], r[8:11], r[11:14]
            ab = b - a
            t = ca.fmin(ca.fmax(ca.dot(p - a, ab) / ca.fmax(ca.dot(ab, ab), _TINY2), 0.0), 1.0)
            hk = _gnorm(p - a - t * ab) - rad
            hs.append(ca.if_else(r[0] > 0.5, hk, FAR))
            vs.append((1 - t) * va + t * vb)
            ons.append(r[0] > 0.5)
        H = ca.vertcat(*hs)
        m = ca.mmin(H)
        e = ca.vertcat(*[ca.if_else(ons[k], ca.exp(-(hs[k] - m) / tau), 0.0) for k in range(K)])
        se = ca.fmax(ca.sum1(e), 1e-300)
        h = m - tau * ca.log(se)
        sm = e / se
        g = ca.gradient(h, p)
        # exact −∂h/∂t: Σ_k softmax_k ∂h_k/∂t, ∂h_k/∂t = −grad h_k · v_k (envelope theorem)
        dhdt = 0
        vel = 0
        for k in range(K):
            dhdt = dhdt - sm[k] * ca.dot(ca.gradient(hs[k], p), vs[k])
            vel = vel + sm[k] * vs[k]
    elif kind == "disc":
        p = ca.SX.sym("p", 3)
        c, alpha, w = th[2:5], th[5], th[6:9]
        h = ca.atan2(_gnorm(ca.cross(p, c)), ca.dot(p, c)) - alpha
        ga = ca.gradient(h, p)
        g = ga - ca.dot(ga, p) * p
        vel = ca.cross(w, p)
        dhdt = -ca.dot(g, vel)
    elif kind == "cone":
        p = ca.SX.sym("p", 4)
        a, ang, sgn, w = th[2:5], th[5], th[6], th[7:10]
        z = ca.SX.sym("z", 3)
        hz = sgn * (ca.atan2(_gnorm(ca.cross(z, a)), ca.dot(z, a)) - ang)
        gz = ca.gradient(hz, z)
        R = _rotmat(p)
        zr = R[:, 2]
        subs = lambda e: ca.substitute(e, z, zr)      # noqa: E731
        h = subs(hz)
        g = ca.cross(ca.DM([0, 0, 1.0]), R.T @ subs(gz))
        vel = R.T @ w
        dhdt = -ca.dot(g, vel)
    else:
        raise ValueError(f"unknown obstacle kind {show(kind)}")
    return ca.Function(f"obs_{kind}", [p, th], [h, g, vel, dhdt])


def _bias_direction(space, x_pos, n, th, settings):
    """A tangent of obstacle i's boundary at x (ℝ³ only; S² and SO(3) are written in closed form
    in :func:`modulation_function`)."""
    return ca.cross(settings[1:4], n)


def _sine_distance(sgn, sn, cs, ca_, sa_):
    """h̃ = sin h for h = sgn (θ − α) given sin θ, cos θ, cos α, sin α, continued by 2 − sin h
    past h = π/2: no atan2, the same zero set and normal as h, monotone in h on (−π/2, π), and
    h̃ ≥ sin r ⇔ h ≥ r for r < π/2 (so ψ(h̃ / sin r) has the same influence band as ψ(h / r))."""
    sh = sgn * (sn * ca_ - cs * sa_)
    ch = cs * ca_ + sn * sa_
    return ca.if_else((ch < 0) * (sh > 0), 2.0 - sh, sh)


def _closed_form(kind, th, x, R):
    """(h, h̃, n, v, b) of a disc (S²) or cone (SO(3)) in closed form: h the exact geodesic
    distance (the clearance output), h̃ :func:`_sine_distance` (what ψ and the weights use), n the
    unit normal (|grad h| = 1 exactly: the gradient of a geodesic distance), v the material velocity
    at x, b a tangent of the boundary (the bias direction), all in the tangent coordinates."""
    if kind == "disc":
        c, alpha, w = th[2:5], th[5], th[6:9]
        xc = ca.cross(x, c)
        sn = _gnorm(xc)                        # sin θ, θ = ∠(x, c); ≥ √_TINY2 (only at x = ±c)
        cs = ca.dot(x, c)
        h = ca.atan2(sn, cs) - alpha
        ht = _sine_distance(1.0, sn, cs, th[9], th[10])
        inv = 1.0 / sn
        n = (cs * x - c) * inv                 # the unit tangent at x pointing away from c
        return h, ht, n, ca.cross(w, x), -xc * inv     # b = x × n: along the boundary circle
    # cone: b = Rᵀa (the cone's axis in body coordinates); z = R e_z, so ∠(z, a) = atan2(|e_z × b|, b_z)
    a, ang, sgn, w = th[2:5], th[5], th[6], th[7:10]
    b = R.T @ a
    sn = ca.sqrt(ca.fmax(b[0] ** 2 + b[1] ** 2, _TINY2))
    h = sgn * (ca.atan2(sn, b[2]) - ang)
    ht = _sine_distance(sgn, sn, b[2], th[10], th[11])
    # body angular velocity ξ turns z by R(ξ × e_z), so grad h = sgn e_z × Rᵀ grad_z ∠ = sgn (b_y, −b_x, 0)/sn
    n = sgn / sn * ca.vertcat(b[1], -b[0], 0.0)
    return h, ht, n, R.T @ w, ca.vertcat(b[0], b[1], 0.0)


def modulation_function(manifold, capacity: dict | None = None) -> ca.Function:
    """The modulation as one SX Function ``(x, f, Θ, S) → (f_mod, h)``.

    x : a point of ``manifold``; f : the DS's tangent vector at x (the manifold's tangent
    coordinates); Θ : :func:`pack` of the scene (every slot's active flag, influence, pose, size
    and velocities); S = (β, bias axis (3,), κ) (the bias of the saddles, the axis used on ℝ³; the
    barrier's gain); f_mod : the modulated tangent vector; h : each slot's defining-function value
    (``FAR`` for an inactive slot), in slot order.

    Cost: O(K) in the number of slots K (the weights are normalised by one sum, |u| is taken once,
    S² and SO(3) normals are closed forms with one shared rotation matrix).
    """
    space = space_of(manifold)
    cap = _norm_capacity(space, capacity)
    npt, ntg = int(np.prod(manifold.point_shape)), int(np.prod(manifold.tangent_shape))
    x, f = ca.SX.sym("x", npt), ca.SX.sym("f", ntg)
    slots = _slots(space, cap)
    nth = sum(n * size for _, n, size in slots)
    TH, S = ca.SX.sym("theta", nth), ca.SX.sym("settings", N_SETTINGS)
    # the obstacle space's point and the DS velocity in its orthonormal coordinates
    Rx = _rotmat(x[0:4]) if isinstance(manifold, (SE3, SO3)) else None
    if isinstance(manifold, SE3):
        pos, u_f = x[4:7], Rx @ f[3:6]
    else:
        pos, u_f = x, f
    hs, hts, ns, vs, bs, inv_r, on = [], [], [], [], [], [], []
    off = 0
    for kind, n, size in slots:
        if n == 0 or size <= 3:
            continue
        F = _kind_function(kind, size) if space == "R3" else None
        for _ in range(n):
            th = TH[off:off + size]
            off += size
            if F is None:
                h, ht, nrm, v, b = _closed_form(kind, th, x, Rx)
            else:
                h, g, v, dh = F(pos, th)
                ht = h
                gn = _gnorm(g)
                nrm = g / gn
                if kind == "capsules":   # the normal part set to the boundary's true normal speed
                    v = v + (-dh / gn - ca.dot(v, nrm)) * nrm
                # (rigid kinds: −∂h/∂t / |grad h| = n·v already)
                b = _bias_direction(space, pos, nrm, th, S)
                b = b - ca.dot(b, nrm) * nrm
            hs.append(h), hts.append(ht), ns.append(nrm), vs.append(v), bs.append(b)
            inv_r.append(th[1]), on.append(th[0])
    K = len(hs)
    if K == 0:
        return ca.Function("obstacle_mod", [x, f, TH, S], [f, ca.SX(0, 1)], ["x", "f", "theta", "settings"],
                           ["f_mod", "h"])
    # ψ (the active flag is 0 or 1: a product, not a branch), and the sum-normalised weights
    psis = []
    for i in range(K):
        s = ca.fmin(ca.fmax(hts[i] * inv_r[i], 0.0), 1.0)
        psis.append(on[i] * (1.0 - s) ** 2)
    e = [psis[i] / ca.fmax(hts[i], _HMIN) for i in range(K)]
    esum = e[0]
    for i in range(1, K):
        esum = esum + e[i]
    inv_e = 1.0 / ca.fmax(esum, _TINY2)
    a = [psis[i] * e[i] * inv_e for i in range(K)]
    vbar = 0
    for i in range(K):
        vbar = vbar + a[i] * vs[i]
    u0 = u_f - vbar
    nu = _gnorm(u0)
    beta, kappa = S[0], S[4]
    bias_gain = beta / (4.0 * nu)
    speed = nu + ca.sqrt(ca.dot(vbar, vbar))
    u = u0
    push = 0
    for i in range(K):
        un = ca.dot(u, ns[i])
        un0 = ca.dot(u0, ns[i])
        u = (1.0 + a[i]) * u - (2.0 * a[i] * un) * ns[i] + (a[i] * bias_gain * (nu - un0) ** 2) * bs[i]
        push = push + (a[i] * psis[i]) * ns[i]
    # the change, added to f: beyond every influence distance it is exactly 0, so f_mod = f bit for bit
    du = (u + vbar + (kappa * speed) * push) - u_f
    if isinstance(manifold, SE3):
        f_mod = ca.vertcat(f[0:3], f[3:6] + Rx.T @ du)
    elif space == "S2":
        f_mod = f + du - ca.dot(du, x) * x
    else:
        f_mod = f + du
    H = ca.vertcat(*[ca.if_else(on[i] > 0.5, hs[i], FAR) for i in range(K)])
    return ca.Function("obstacle_mod", [x, f, TH, S], [f_mod, H], ["x", "f", "theta", "settings"], ["f_mod", "h"],
                       {"cse": True})


_COMPILED: dict = {}


def compiled_modulation(manifold, capacity=None, compile: bool = True):
    """(single, batch) Functions of :func:`modulation_function` (batch: ``BATCH`` points, every
    input per point), compiled C (cached on disk and per process) or CasADi's VM."""
    space = space_of(manifold)
    cap = _norm_capacity(space, capacity)
    key = (manifold, tuple(sorted(cap.items())), compile)
    if key not in _COMPILED:
        F = modulation_function(manifold, cap)
        Fb = F.map("obstacle_mod_batch", "serial", BATCH, [], [])
        if compile:
            try:
                lib = compile_cached([F, Fb], f"obstacles_{space}", flags=C_FLAGS)
                F, Fb = lib["obstacle_mod"], lib["obstacle_mod_batch"]
            except CompilerNotFoundError:
                pass
        _COMPILED[key] = (F, Fb)
    return _COMPILED[key]


# ---------------------------------------------------------------------------------------------
# the user object
# ---------------------------------------------------------------------------------------------
class ObstacleDS:
    """A DS of this library modulated around obstacles (see the module docstring for the
    formula, the guarantees and their assumptions).

    Parameters
    ----------
    ds : ``CurveDS``, ``MultiCurveDS``, ``VariableDampingDS`` or anything with ``.manifold``
        (Euclidean(3), SE3, Sphere(2), SO3) and a batched ``ds(x)`` → tangent vectors
    obstacles : the scene (kinds of this module for the DS's manifold: ℝ³ / SE(3):
        :class:`Ellipsoid`, :func:`Ball`, :class:`Box`, :class:`CapsuleUnion`, :func:`Capsule`;
        S²: :class:`GeodesicDisc`; SO(3): :class:`ToolAxisCone`)
    capacity : slots per kind (the compiled graph's fixed size; default :data:`DEFAULT_CAPACITY`
        and at least what ``obstacles`` needs)
    bias : β of the tangential bias that moves trajectories off the saddles (0: the plain
        modulation)
    bias_axis : ℝ³ / SE(3): the world axis the bias circulates about (default vertical)
    barrier : κ, the outward speed on a boundary as a share of |f − v̄| + |v̄| (default
        :data:`DEFAULT_BARRIER`; 0: the plain modulation, impenetrable in continuous time only)
    compile : compiled C (default) or CasADi's VM

    ``ods(x)`` (x one point or (B, *point_shape)), ``ods(x, obstacles)`` for another scene,
    :meth:`update` to replace the scene (thread-safe: a new vector, never mutated), :meth:`clearance`,
    :meth:`rollout` (moving obstacles).
    """

    def __init__(self, ds, obstacles: Sequence = (), capacity: dict | None = None, bias: float = 0.2,
                 bias_axis=(0.0, 0.0, 1.0), barrier: float = DEFAULT_BARRIER, compile: bool = True):
        M = getattr(ds, "manifold", None)
        if M is None or not callable(ds):
            raise ValueError("ObstacleDS: ds must be a DS of this library (a .manifold and ds(x))")
        self.ds, self.manifold = ds, M
        self.space = space_of(M)
        obstacles = list(obstacles)
        cap = _norm_capacity(self.space, capacity)
        if capacity is None:            # grow the default to what the scene needs
            for o in obstacles:
                if getattr(o, "kind", None) == "capsules":
                    u, k = cap["capsules"]
                    cap["capsules"] = (max(u, sum(1 for p in obstacles if getattr(p, "kind", "") == "capsules")),
                                       max(k, o.n_capsules))
                elif getattr(o, "kind", None) in cap:
                    cap[o.kind] = max(cap[o.kind], sum(1 for p in obstacles if getattr(p, "kind", "") == o.kind))
        self.capacity = cap
        if not (math.isfinite(bias) and bias >= 0):
            raise ValueError(f"ObstacleDS: bias must be ≥ 0 and finite, got {show(bias)}")
        self.bias = float(bias)
        if not (isinstance(barrier, (int, float, np.floating)) and math.isfinite(barrier) and barrier >= 0):
            raise ValueError(f"ObstacleDS: barrier must be ≥ 0 and finite, got {show(barrier)}")
        self.barrier = float(barrier)
        ax = _vec("ObstacleDS: bias_axis", bias_axis, 3)
        self.settings = np.concatenate([[self.bias], ax, [self.barrier]])
        self._single, self._batch = compiled_modulation(M, cap, compile)
        self._fs = BufferedFunction(self._single)
        self._fb = BufferedFunction(self._batch)
        self._npt = int(np.prod(M.point_shape))
        self._ntg = int(np.prod(M.tangent_shape))
        self._check = M.point_check("ObstacleDS")
        self.update(obstacles)

    # -- the scene ---------------------------------------------------------------------------
    def pack(self, obstacles: Sequence) -> np.ndarray:
        """Θ for ``obstacles`` (what the generated C takes)."""
        return pack(self.space, self.capacity, obstacles)

    def update(self, obstacles: Sequence):
        """Replace the scene (new poses, velocities, sizes, count within the capacity): no recompile."""
        theta = self.pack(list(obstacles))
        theta.flags.writeable = False
        self.obstacles, self.theta = tuple(obstacles), theta   # readers take self.theta once

    def advance(self, theta, t: float, stop: bool = False) -> np.ndarray:
        """Θ after every obstacle moved for ``t`` seconds at its constant velocities (numpy,
        vectorised over rows: (n_θ,) or (B, n_θ)); ``stop``: then at rest (velocities zeroed).
        The same motion as each kind's ``moved(t)``, on the packed vector."""
        th = np.array(theta, dtype=float)
        T = th.reshape(-1, self.n_theta)
        ops = _np_ops()
        off = 0
        for kind, n, size in _slots(self.space, self.capacity):
            if size <= 3:
                continue
            for _ in range(n):
                r = T[:, off:off + size]
                if kind in ("ellipsoid", "box"):
                    v0 = 12 if kind == "ellipsoid" else 13
                    r[:, 2:5] += t * r[:, v0:v0 + 3]
                    dq = np.asarray(quat_exp(ops, t * r[:, v0 + 3:v0 + 6]))
                    q = np.asarray(quat_mul(ops, dq, r[:, 5:9]))
                    r[:, 5:9] = q / np.linalg.norm(q, axis=1, keepdims=True)
                    if stop:
                        r[:, v0:v0 + 6] = 0.0
                elif kind == "capsules":
                    K = (size - 3) // 14
                    c = r[:, 3:].reshape(-1, K, 14)
                    c[..., 1:4] += t * c[..., 8:11]
                    c[..., 4:7] += t * c[..., 11:14]
                    if stop:
                        c[..., 8:14] = 0.0
                    r[:, 3:] = c.reshape(-1, K * 14)
                else:
                    a0, w0 = 2, (6 if kind == "disc" else 7)
                    dq = np.asarray(quat_exp(ops, t * r[:, w0:w0 + 3]))
                    r[:, a0:a0 + 3] = np.asarray(quat_rotate(ops, dq, r[:, a0:a0 + 3]))
                    if stop:
                        r[:, w0:w0 + 3] = 0.0
                T[:, off:off + size] = r
                off += size
        return T.reshape(th.shape)

    @property
    def n_theta(self) -> int:
        return int(self._single.nnz_in(2))

    # -- evaluation ----------------------------------------------------------------------------
    def _points(self, x):
        x = np.asarray(x, dtype=float)
        sh = tuple(self.manifold.point_shape)
        single = x.shape == sh
        xb = x[None] if single else x
        if xb.ndim != 2 or xb.shape[1:] != sh:
            raise ValueError(f"ObstacleDS: x must have shape {sh} or (B, {sh[0]}), got {x.shape}")
        return self._check.check(xb, single), single

    def _theta_rows(self, obstacles, B):
        if obstacles is None:
            th = self.theta
        elif isinstance(obstacles, np.ndarray):
            th = np.asarray(obstacles, dtype=float)
        else:
            th = self.pack(list(obstacles))
        if th.shape == (self.n_theta,):
            return np.broadcast_to(th, (B, self.n_theta))
        if th.shape != (B, self.n_theta):
            raise ValueError(f"ObstacleDS: a packed scene must be ({self.n_theta},) or ({B}, {self.n_theta}), got {th.shape}")
        return th

    def modulate(self, x, f, obstacles=None):
        """(f_mod, h): the modulation of given tangent vectors f at points x, (B, …) or one;
        ``obstacles``: a list, a packed Θ (n_θ,) or one per point (B, n_θ); default the scene."""
        xb, single = self._points(x)
        B = xb.shape[0]
        fb = np.asarray(f, dtype=float).reshape(B, self._ntg)
        th = self._theta_rows(obstacles, B)
        if B == 1:
            fm, h = self._fs(xb[0], fb[0], th[0], self.settings)
            fm, h = fm.copy()[None], h.copy()[None]
        else:
            nb = self._batch.nnz_in(0) // self._npt
            pad = (-B) % nb
            X = np.concatenate([xb, np.repeat(xb[-1:], pad, 0)]) if pad else xb
            Fv = np.concatenate([fb, np.repeat(fb[-1:], pad, 0)]) if pad else fb
            T = np.concatenate([th, np.repeat(th[-1:], pad, 0)]) if pad else th
            S = np.tile(self.settings, nb)
            outs, hs = [], []
            for i in range(0, X.shape[0], nb):
                # map's inputs are horizontal concatenations: column-major = one point after another
                fm, h = self._fb(X[i:i + nb].ravel(), Fv[i:i + nb].ravel(), T[i:i + nb].ravel(), S)
                outs.append(fm.reshape(nb, self._ntg).copy())
                hs.append(h.reshape(nb, -1).copy())
            fm, h = np.concatenate(outs)[:B], np.concatenate(hs)[:B]
        if not np.all(np.isfinite(fm)):
            raise FloatingPointError("ObstacleDS: non-finite modulated velocity (please report)")
        return (fm[0], h[0]) if single else (fm, h)

    def __call__(self, x, obstacles=None):
        """f_mod(x): the modulated tangent vector (batched over a leading axis)."""
        xb, single = self._points(x)
        f = np.asarray(self.ds(xb), dtype=float).reshape(xb.shape[0], self._ntg)
        fm, _ = self.modulate(xb, f, obstacles)
        return fm[0] if single else fm

    def clearance(self, x, obstacles=None):
        """Each active obstacle's h at x (the manifold's distance to it where the kind is exact),
        in the order of ``obstacles`` within each kind's slot order: (n_obstacles,) or (B, n)."""
        xb, single = self._points(x)
        _, h = self.modulate(xb, np.zeros((xb.shape[0], self._ntg)), obstacles)
        h = h[:, h[0] < FAR / 2] if h.size else h
        return h[0] if single else h

    def rollout(self, x0, dt: float, n_steps: int, obstacles_at=None, return_clearance: bool = False):
        """x_{k+1} = exp_{x_k}(dt f_mod(x_k, t_k)), t_k = k dt; x0 one point or (B, …).

        ``obstacles_at``: None (the scene moving at its obstacles' constant velocities,
        ``o.moved(t)``), a callable t ↦ a list of obstacles or a packed Θ ((n_θ,) or (B, n_θ)), or
        a sequence of n_steps such scenes. ``return_clearance``: also the smallest h over the
        obstacles at each state ((n_steps+1,) or (B, n_steps+1); +``FAR`` without obstacles).
        """
        if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"ObstacleDS.rollout: dt must be positive and finite, got {show(dt)}")
        if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
            raise ValueError(f"ObstacleDS.rollout: n_steps must be a positive integer, got {show(n_steps)}")
        xb, single = self._points(x0)
        B = xb.shape[0]
        M = self.manifold
        if obstacles_at is None:
            scene = self.obstacles
            obstacles_at = lambda t: [o.moved(t) for o in scene]      # noqa: E731
        elif not callable(obstacles_at):
            seq = list(obstacles_at)
            if len(seq) < n_steps:
                raise ValueError(f"ObstacleDS.rollout: {len(seq)} scenes for {n_steps} steps")
            obstacles_at = lambda t, _s=seq: _s[min(int(round(t / dt)), len(_s) - 1)]   # noqa: E731
        X = np.empty((B, n_steps + 1, self._npt))
        X[:, 0] = xb
        hmin = np.full((B, n_steps + 1), FAR)
        for k in range(n_steps):
            t = k * dt
            th = self._theta_rows(obstacles_at(t), B)
            f = np.asarray(self.ds(X[:, k]), dtype=float).reshape(B, self._ntg)
            fm, h = self.modulate(X[:, k], f, th)
            if h.size:
                hmin[:, k] = h.min(axis=1)
            X[:, k + 1] = M.exp(X[:, k], dt * fm)
        if hmin.shape[1] and True:
            th = self._theta_rows(obstacles_at(n_steps * dt), B)
            _, h = self.modulate(X[:, -1], np.zeros((B, self._ntg)), th)
            if h.size:
                hmin[:, -1] = h.min(axis=1)
        X = X.reshape((B, n_steps + 1) + tuple(M.point_shape))
        if single:
            X, hmin = X[0], hmin[0]
        return (X, hmin) if return_clearance else X
