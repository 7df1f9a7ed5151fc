"""Single-pose SE(3) maps for the loop, in the layout of ``cdsm_casadi.SE3`` (fast, via Pinocchio).

Poses are (7,) = (q_wxyz, xyz) and twists (6,) = (ω, v) in the body frame, as in
``cdsm_casadi.geometry.manifolds.SE3``; Pinocchio orders twists (v, ω) and quaternions xyzw, and these
helpers do the reordering in one place. The library's batched numpy maps cost ~0.1–0.2 ms per
call on one pose; Pinocchio's C++ maps ~2 µs, which is what keeps the online re-fit of the arm
curve and the per-tick distance well under budget. Tests check these against the library.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

#: (ω, v) ↔ (v, ω): the same permutation both ways
SWAP = np.array([3, 4, 5, 0, 1, 2])


def to_se3(p: np.ndarray) -> "pin.SE3":
    """(q_wxyz, xyz) → pin.SE3 (the quaternion must be unit)."""
    return pin.XYZQUATToSE3(np.array([p[4], p[5], p[6], p[1], p[2], p[3], p[0]]))


def from_se3(M: "pin.SE3") -> np.ndarray:
    """pin.SE3 → (q_wxyz, xyz), w ≥ 0."""
    x, y, z, qx, qy, qz, qw = pin.SE3ToXYZQUAT(M)
    s = -1.0 if qw < 0 else 1.0
    return np.array([s * qw, s * qx, s * qy, s * qz, x, y, z])


def matrix_to_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return from_se3(pin.SE3(np.asarray(R, dtype=float), np.asarray(t, dtype=float)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return pin.Quaternion(w, x, y, z).toRotationMatrix()


def log(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Body twist (ω, v) of Log(x⁻¹ y)."""
    return pin.log6(to_se3(x).actInv(to_se3(y))).vector[SWAP]


def exp(x: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """x · Exp(ξ), ξ = (ω, v); the quaternion sign follows x (continuous along a curve)."""
    out = from_se3(to_se3(x) * pin.exp6(np.asarray(xi, dtype=float)[SWAP]))
    if np.dot(out[:4], x[:4]) < 0:
        out[:4] *= -1
    return out


def dexp(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """d/dε [Exp(u + ε w)] in the body frame at Exp(u) (right Jacobian of Exp), (ω, v) order."""
    J = pin.Jexp6(np.asarray(u, dtype=float)[SWAP])
    return (J @ np.asarray(w, dtype=float)[SWAP])[SWAP]


def dist(x: np.ndarray, y: np.ndarray, length_scale: float) -> float:
    """Screw distance √(L_c² ‖ω‖² + ‖v‖²) of Log(x⁻¹ y) (``SE3(length_scale).dist``)."""
    xi = pin.log6(to_se3(x).actInv(to_se3(y))).vector
    return float(np.sqrt(length_scale * length_scale * (xi[3] * xi[3] + xi[4] * xi[4] + xi[5] * xi[5])
                         + xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]))
