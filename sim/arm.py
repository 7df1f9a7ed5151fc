"""The simulated human arm and the online SE(3) dressing curve built from its keypoints.

Keypoints: shoulder S, elbow E, wrist W (3,) each, in the robot base frame. The robot holds the
garment's ring at its rim, so the TCP travels *above* the arm axis by the ring radius, with
the ring's plane across the arm:

* travel direction d: the forearm direction (W → E) at the start, the bisector of forearm and
  upper arm at the elbow, the upper-arm direction (E → S) at the end;
* position: the arm-axis point + ``ring_radius`` · n, n the unit component across d of the
  ring's held side ``rim`` (a world direction; +z by default: the rim's top); the start lies ``approach`` beyond the wrist (the ring passes over the hand first), the end
  ``shoulder_stop`` before the shoulder (the armpit stops the ring);
* orientation (TCP frame): x along d, z = −n (the gripper points down at the arm axis, through
  the ring centre), y = z × x.

These three key poses P₀ (hand), P₁ (elbow), P₂ (shoulder) define the 2-segment composite
quadratic Bézier on SE(3) in closed form (no fit), in the library's parametrisation
γ_j(t) = p_j Exp(2(1 − t)t w₂ⱼ + t² w₃ⱼ):

    p₀ = P₀,  w₃₀ = Log(P₀⁻¹ P₁),  w₂₀ = w₃₀ − ¼ Log(P₀⁻¹ P₂)
    (p₁, w₂₁) from the C⁰/C¹ conditions (``cdsm_casadi.curves.curve.next_segment``, d exp form)
    w₃₁ = Log(p₁⁻¹ P₂)

so γ(0) = P₀, γ(½) = P₁, γ(1) = P₂ (to rounding) and dγ/ds is continuous at the elbow by
construction. The tangent at the elbow, 2(w₃₀ − w₂₀) per segment parameter, is the chord
P₀ → P₂ seen from P₀ (Catmull–Rom-like), so a straight arm gives a straight curve at constant
speed. Flat numpy (no CasADi) so the re-fit fits in a camera frame: see ``cdsm bench sim``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdsm_casadi.core.messages import show
from cdsm_casadi.curves.curve import BezierCurve
from cdsm_casadi.geometry.manifolds import SE3

from . import se3np


@dataclass(frozen=True)
class RingGeometry:
    """Offsets of the TCP path from the arm's keypoints [m]."""

    ring_radius: float = 0.10     # TCP off the arm axis, towards ``rim``
    approach: float = 0.18        # curve start beyond the wrist (over the hand)
    shoulder_stop: float = 0.06   # curve end before the shoulder
    #: the side of the ring the gripper holds, a world direction (its part across the arm is n):
    #: (0, 0, 1), the rim's top, for the Franka; the mobile manipulator holds the side facing it
    #: (``cdsm_casadi.sim.mobile_dressing.KINOVA_RING``)
    rim: tuple = (0.0, 0.0, 1.0)

    def __post_init__(self):
        for k in ("ring_radius", "approach", "shoulder_stop"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"RingGeometry: {k} must be finite and ≥ 0, got {show(v)}")
        r = np.asarray(self.rim, dtype=float)
        if r.shape != (3,) or not np.all(np.isfinite(r)) or np.linalg.norm(r) < 1e-9:
            raise ValueError(f"RingGeometry: rim must be a non-zero finite 3-vector, got {show(self.rim)}")


def check_keypoints(keypoints, min_segment: float = 0.05) -> np.ndarray:
    """(3, 3) array of shoulder, elbow, wrist positions, validated.

    Raises ValueError for a wrong shape, non-finite entries, or segments shorter than
    ``min_segment`` (coincident keypoints). (An arm pointing straight up or down, with no
    "across" direction for the ring offset, raises in :func:`key_poses`.)
    """
    k = np.asarray(keypoints, dtype=float)
    if k.shape != (3, 3):
        raise ValueError(f"keypoints must be (3, 3) = shoulder, elbow, wrist positions, got {k.shape}")
    if not np.isfinite(k).all():
        raise ValueError("keypoints have non-finite entries")
    for name, a, b in (("upper arm (shoulder–elbow)", 0, 1), ("forearm (elbow–wrist)", 1, 2)):
        e = k[a] - k[b]
        n = np.sqrt(e @ e)
        if n < min_segment:
            raise ValueError(f"keypoints: {name} is {n:.3g} m long (< {min_segment} m): coincident keypoints?")
    return k


def _unit(v, what):
    n = np.sqrt(v @ v)
    if n < 1e-9:
        raise ValueError(f"{what}: zero direction")
    return v / n


def _frame_pose(p, d, ring_radius, rim=(0.0, 0.0, 1.0)):
    """TCP pose (7,) for arm-axis point ``p`` and travel direction ``d`` (unit): x = d, z = −n,
    position p + ring_radius · n, n the unit component of ``rim`` (unit) across d."""
    e = np.asarray(rim, dtype=float)
    e = e / np.sqrt(e @ e)
    n = e - (e @ d) * d
    nn = np.sqrt(n @ n)
    if nn < 0.2:   # arm within ~11.5° of the rim direction (of vertical for the default rim)
        raise ValueError("keypoints: the arm is (nearly) along the ring's rim direction (vertical, by default); "
                         "the ring offset direction is undefined")
    n /= nn
    R = np.empty((3, 3))
    R[:, 0] = d
    R[:, 1] = (d[1] * n[2] - d[2] * n[1], d[2] * n[0] - d[0] * n[2], d[0] * n[1] - d[1] * n[0])  # −n × d
    R[:, 2] = -n
    return se3np.matrix_to_pose(R, p + ring_radius * n)


def key_poses(keypoints, ring: RingGeometry = RingGeometry()) -> np.ndarray:
    """(3, 7) TCP poses (q_wxyz, xyz) at the hand, the elbow and the shoulder (see module doc)."""
    S, E, W = check_keypoints(keypoints)
    d_fore = _unit(E - W, "forearm")
    d_upper = _unit(S - E, "upper arm")
    d_elbow = _unit(d_fore + d_upper, "elbow bisector (arm folded back on itself)")
    out = np.empty((3, 7))
    out[0] = _frame_pose(W - ring.approach * d_fore, d_fore, ring.ring_radius, ring.rim)
    out[1] = _frame_pose(E, d_elbow, ring.ring_radius, ring.rim)
    out[2] = _frame_pose(S - ring.shoulder_stop * d_upper, d_upper, ring.ring_radius, ring.rim)
    # one quaternion hemisphere along the curve (both signs are the same pose)
    for i in (1, 2):
        if out[i, :4] @ out[i - 1, :4] < 0:
            out[i, :4] *= -1
    return out


def curve_vector_from_poses(P: np.ndarray) -> np.ndarray:
    """Flat ``BezierCurve.to_vector()`` layout (2 segments on SE3) through the poses P (3, 7)."""
    P0, P1, P2 = P
    w3_0 = se3np.log(P0, P1)
    w2_0 = w3_0 - 0.25 * se3np.log(P0, P2)
    p1 = se3np.exp(P0, w3_0)
    w2_1 = se3np.dexp(w3_0, w3_0 - w2_0)
    w3_1 = se3np.log(p1, P2)
    return np.concatenate([P0, p1, w2_0, w2_1, w3_0, w3_1])


def arm_curve(keypoints, ring: RingGeometry = RingGeometry(),
              manifold: SE3 = SE3(length_scale=0.1)) -> BezierCurve:
    """The 2-segment SE(3) dressing curve along the arm (a ``BezierCurve``; see module doc)."""
    if not isinstance(manifold, SE3):
        raise TypeError(f"arm_curve: manifold must be SE3, got {show(manifold)}")
    return BezierCurve.from_vector(manifold, 2, curve_vector_from_poses(key_poses(keypoints, ring)))


class ArmTracker:
    """Keypoint estimates as a camera tracker delivers them: keep the last good one.

    ``update(keypoints, confidence)`` accepts the estimate when ``confidence ≥ threshold``;
    otherwise the last good estimate stays. Returns True when the estimate changed (the curve
    must be rebuilt).
    """

    def __init__(self, keypoints, threshold: float = 0.9, ring: RingGeometry = RingGeometry()):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"ArmTracker: threshold must lie in [0, 1], got {show(threshold)}")
        self.threshold = float(threshold)
        self.ring = ring
        self.keypoints = check_keypoints(keypoints).copy()
        key_poses(self.keypoints, ring)           # raises for an unusable first estimate
        self.rejected = 0
        self.accepted = 0

    def update(self, keypoints, confidence: float) -> bool:
        """Take the estimate if ``confidence ≥ threshold``; return True when it was taken.

        A low-confidence estimate is ignored whatever it holds (NaN, jumps). A confident one
        must be valid: an unusable confident estimate (NaN, coincident keypoints, wrong shape)
        is an upstream bug and raises ValueError.
        """
        c = float(confidence)
        if not np.isfinite(c):
            raise ValueError(f"ArmTracker: confidence must be finite, got {show(confidence)}")
        if c < self.threshold:
            self.rejected += 1
            return False
        k = check_keypoints(keypoints)
        key_poses(k, self.ring)
        self.keypoints = k.copy()
        self.accepted += 1
        return True
