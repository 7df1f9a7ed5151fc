"""Rotations and rigid motions as Lie groups with body-frame tangent vectors.

* ``SO3``: unit quaternions ``(4,)`` in ``wxyz`` order (the double cover of SO(3)); tangent
  vectors are body angular velocities ω ``(3,)``.  ``log`` takes the shortest rotation, so
  ``log(q) == log(-q)`` and distances are rotation angles in [0, π].
* ``SE3``: ``(7,)`` = ``wxyz`` quaternion then translation t, the group H₁ ⋉ ℝ³ with
  ``(q₁, t₁)(q₂, t₂) = (q₁q₂, t₁ + R(q₁) t₂)``; tangent vectors are body twists (ω, v) ``(6,)``;
  metric √(L_c² ‖ω‖² + ‖v‖²) (the paper's screw distance, section 5-A).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import casadi as ca
from scipy.spatial.transform import Rotation

from ...core._ops import NP
from ...core._ops import backend, even_fn
from ...core.messages import show
from .base import LieGroup, as_rng
from .sphere import EPS, atan2_over_r, cos_sqrt, sinc_sqrt

# Taylor coefficients in θ² (θ² < EPS).
# B(θ) = (θ - sin θ)/θ³
_B = [1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800]
# C(θ) = (1 - (θ/2) cot(θ/2)) / θ²   (the [ω]ײ coefficient of V⁻¹)
_C = [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000]


# -- quaternion and vector algebra (components along the last axis) -----------------------
def _cross(ops, a, b):
    a1, a2, a3 = ops.comps(a, 3)
    b1, b2, b3 = ops.comps(b, 3)
    return ops.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1])


def quat_mul(ops, p, q):
    pw, px, py, pz = ops.comps(p, 4)
    qw, qx, qy, qz = ops.comps(q, 4)
    return ops.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ])


def quat_conj(ops, q):
    w, x, y, z = ops.comps(q, 4)
    return ops.stack([w, -x, -y, -z])


def quat_rotate(ops, q, v):
    """R(q) v = v + 2w (u × v) + 2 u × (u × v), u the vector part."""
    w = ops.comps(q, 4)[0]
    u = ops.segment(q, 1, 4)
    uv = _cross(ops, u, v)
    return v + ops.scale(2.0 * w, uv) + 2.0 * _cross(ops, u, uv)


def quat_exp(ops, w):
    """Unit quaternion of the rotation vector ω (angle θ = ‖ω‖)."""
    t2 = ops.dot(w, w)
    c = cos_sqrt(ops, t2 / 4.0)                # cos(θ/2)
    s = 0.5 * sinc_sqrt(ops, t2 / 4.0)         # sin(θ/2)/θ
    return ops.concat([ops.stack([c]), ops.scale(s, w)])


def quat_log(ops, q):
    """Rotation vector of the shortest rotation: hemisphere flip (w ≥ 0), then 2 atan2(|u|, w)."""
    w = ops.comps(q, 4)[0]
    sgn = ops.where(w < 0, -1.0 + 0 * w, 1.0 + 0 * w)
    u = ops.scale(sgn, ops.segment(q, 1, 4))
    return ops.scale(2.0 * atan2_over_r(ops, ops.dot(u, u), sgn * w), u)


def quat_to_matrix(ops, q):
    """Rotation matrix (3, 3) of a unit quaternion (numpy: (..., 3, 3))."""
    w, x, y, z = ops.comps(q, 4)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    if ops.name == "numpy":
        return np.stack([np.stack(np.broadcast_arrays(*r), axis=-1) for r in rows], axis=-2)
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


def _left_jacobian_apply(ops, w, v):
    """V(ω) v = v + A ω×v + B ω×(ω×v), A = (1 − cos θ)/θ² = ½ sinc²(θ/2), B = (θ − sin θ)/θ³."""
    t2 = ops.dot(w, w)
    a = 0.5 * sinc_sqrt(ops, t2 / 4.0) ** 2
    b = even_fn(ops, t2, lambda t: (ops.sqrt(t) - ops.sin(ops.sqrt(t))) / (t * ops.sqrt(t)),
                _B, EPS)
    wv = _cross(ops, w, v)
    return v + ops.scale(a, wv) + ops.scale(b, _cross(ops, w, wv))


def _left_jacobian_inv_apply(ops, w, t):
    """V⁻¹(ω) t = t − ½ ω×t + C ω×(ω×t), C = (1 − (θ/2)cot(θ/2))/θ², valid for θ < 2π."""
    t2 = ops.dot(w, w)

    def exact(tt):
        h = 0.5 * ops.sqrt(tt)
        return (1.0 - h * ops.cos(h) / ops.sin(h)) / tt

    c = even_fn(ops, t2, exact, _C, EPS)
    wt = _cross(ops, w, t)
    return t - 0.5 * wt + ops.scale(c, _cross(ops, w, wt))


def _sign_continuous(demo, qslice):
    """Flip quaternion signs along a (I, ...) sequence so consecutive quaternions have q·q' ≥ 0."""
    demo = np.array(demo, dtype=float, copy=True)
    q = demo[:, qslice]
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    demo[:, qslice] = q * flips[:, None]
    return demo


def _random_quat(rng, shape):
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _shape(size):
    return () if size is None else ((size,) if np.isscalar(size) else tuple(size))


@dataclass(frozen=True)
class SO3(LieGroup):
    """SO(3) via unit quaternions ``wxyz``; tangent vectors are body angular velocities."""

    injectivity_radius: ClassVar[float] = float(np.pi)

    @property
    def point_shape(self):
        return (4,)

    @property
    def tangent_shape(self):
        return (3,)

    @property
    def dim(self):
        return 3

    def identity(self):
        return np.array([1.0, 0.0, 0.0, 0.0])

    def compose(self, g, h):
        ops, (g, h) = backend(g, h)
        return quat_mul(ops, g, h)

    def inverse(self, g):
        ops, (g,) = backend(g)
        return quat_conj(ops, g)

    def group_exp(self, xi):
        ops, (xi,) = backend(xi)
        return quat_exp(ops, xi)

    def group_log(self, g):
        ops, (g,) = backend(g)
        return quat_log(ops, g)

    def inner_algebra(self, u, v):
        ops, (u, v) = backend(u, v)
        return ops.dot(u, v)

    def ambient_to_tangent(self, x, xdot):
        """Body angular velocity ω = 2 vec(q* q̇)."""
        ops, (x, xdot) = backend(x, xdot)
        return 2.0 * ops.segment(quat_mul(ops, quat_conj(ops, x), xdot), 1, 4)

    def canonicalize(self, demo):
        return _sign_continuous(demo, slice(0, 4))

    def act(self, g, p):
        """Rotate the vector(s) ``p`` by ``g``."""
        ops, (g, p) = backend(g, p)
        return quat_rotate(ops, g, p)

    def to_matrix(self, g):
        ops, (g,) = backend(g)
        return quat_to_matrix(ops, g)

    def random_point(self, rng=None, size=None):
        return _random_quat(as_rng(rng), _shape(size))

    def random_tangent(self, x, rng=None, scale=1.0):
        x = np.asarray(x, dtype=float)
        return scale * as_rng(rng).normal(size=x.shape[:-1] + (3,))

    @property
    def point_constraint(self):
        return {"kind": "unit", "start": 0, "stop": 4, "what": "quaternion"}


@dataclass(frozen=True)
class SE3(LieGroup):
    """SE(3) as H₁ ⋉ ℝ³; points ``(7,)`` = (q_wxyz, t), body twists (ω, v).

    ``length_scale`` L_c weighs rotation against translation: ⟨ξ, ξ'⟩ = L_c² ω·ω' + v·v'.
    """

    length_scale: float = 1.0

    def __post_init__(self):
        if not (np.isfinite(self.length_scale) and self.length_scale > 0):
            raise ValueError(f"SE3: length_scale must be positive and finite, got {show(self.length_scale)}")

    @property
    def point_shape(self):
        return (7,)

    @property
    def tangent_shape(self):
        return (6,)

    @property
    def dim(self):
        return 6

    @property
    def name(self):
        return f"SE3(length_scale={self.length_scale:g})"

    def identity(self):
        return np.array([1.0, 0, 0, 0, 0, 0, 0])

    def compose(self, g, h):
        ops, (g, h) = backend(g, h)
        qg, tg = ops.segment(g, 0, 4), ops.segment(g, 4, 7)
        qh, th = ops.segment(h, 0, 4), ops.segment(h, 4, 7)
        return ops.concat([quat_mul(ops, qg, qh), tg + quat_rotate(ops, qg, th)])

    def inverse(self, g):
        ops, (g,) = backend(g)
        qi = quat_conj(ops, ops.segment(g, 0, 4))
        return ops.concat([qi, -quat_rotate(ops, qi, ops.segment(g, 4, 7))])

    def group_exp(self, xi):
        ops, (xi,) = backend(xi)
        w, v = ops.segment(xi, 0, 3), ops.segment(xi, 3, 6)
        return ops.concat([quat_exp(ops, w), _left_jacobian_apply(ops, w, v)])

    def group_log(self, g):
        ops, (g,) = backend(g)
        w = quat_log(ops, ops.segment(g, 0, 4))
        return ops.concat([w, _left_jacobian_inv_apply(ops, w, ops.segment(g, 4, 7))])

    def inner_algebra(self, u, v):
        ops, (u, v) = backend(u, v)
        L2 = self.length_scale ** 2
        return L2 * ops.dot(ops.segment(u, 0, 3), ops.segment(v, 0, 3)) + \
            ops.dot(ops.segment(u, 3, 6), ops.segment(v, 3, 6))

    def ambient_to_tangent(self, x, xdot):
        """Body twist (ω, v) = (2 vec(q* q̇), R(q)ᵀ ṫ)."""
        ops, (x, xdot) = backend(x, xdot)
        q, qd = ops.segment(x, 0, 4), ops.segment(xdot, 0, 4)
        qc = quat_conj(ops, q)
        return ops.concat([2.0 * ops.segment(quat_mul(ops, qc, qd), 1, 4),
                           quat_rotate(ops, qc, ops.segment(xdot, 4, 7))])

    def canonicalize(self, demo):
        return _sign_continuous(demo, slice(0, 4))

    def dist_residual(self, x, y):
        """(L_c ω, v) of log(x⁻¹ y): its squared norm is the screw distance squared."""
        ops, (x, y) = backend(x, y)
        xi = self.log(x, y)
        return ops.concat([self.length_scale * ops.segment(xi, 0, 3), ops.segment(xi, 3, 6)])

    def act(self, g, p):
        """Transform the point(s) ``p``: R(q) p + t."""
        ops, (g, p) = backend(g, p)
        return quat_rotate(ops, ops.segment(g, 0, 4), p) + ops.segment(g, 4, 7)

    def to_matrix(self, g):
        """Homogeneous transform (numpy, (..., 4, 4))."""
        g = np.asarray(g, dtype=float)
        T = np.zeros(g.shape[:-1] + (4, 4))
        T[..., :3, :3] = quat_to_matrix(NP, g[..., :4])
        T[..., :3, 3] = g[..., 4:]
        T[..., 3, 3] = 1.0
        return T

    def from_matrix(self, T):
        """Pose ``(7,)`` (w ≥ 0) from a homogeneous transform (numpy, (..., 4, 4))."""
        T = np.asarray(T, dtype=float)
        lead = T.shape[:-2]
        xyzw = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat()
        q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
        q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
        return np.concatenate([q.reshape(lead + (4,)), T[..., :3, 3]], axis=-1)

    def random_point(self, rng=None, size=None):
        rng = as_rng(rng)
        shape = _shape(size)
        return np.concatenate([_random_quat(rng, shape), rng.normal(size=shape + (3,))], axis=-1)

    def random_tangent(self, x, rng=None, scale=1.0):
        x = np.asarray(x, dtype=float)
        return scale * as_rng(rng).normal(size=x.shape[:-1] + (6,))

    @property
    def point_constraint(self):
        """The wxyz quaternion (entries 0..3) has unit norm; the translation is free."""
        return {"kind": "unit", "start": 0, "stop": 4, "what": "quaternion"}
