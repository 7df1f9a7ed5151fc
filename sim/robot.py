"""The Franka Panda from ``example-robot-data``: 7 DoF (fingers locked), TCP frame, limits.

``load_panda()`` is the one place that loads the robot; the torque loop (``cdsm_casadi.sim.controller``)
and the meshcat scene (``cdsm_casadi.sim.viz``) both take its :class:`Panda`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cdsm_casadi.core.messages import show

try:
    import pinocchio as pin
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("sim needs Pinocchio: pip install -e '.[sim]' (installs pin, meshcat, "
                      "example-robot-data)") from exc

TCP_FRAME = "panda_hand_tcp"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")


@dataclass
class Panda:
    """A 7-DoF Panda (fingers locked) and what the loop needs about it.

    Attributes
    ----------
    model, data : pinocchio Model / Data of the reduced 7-DoF arm (fixed base at the origin).
    visual_model, collision_model : pinocchio GeometryModels matching ``model``.
    tcp : int, frame id of ``panda_hand_tcp``.
    q_neutral : (7,) array, the usual ready posture (inside the joint limits).
    tau_max : (7,) array, effort limits [N m] (``model.effortLimit``).
    q_min, q_max : (7,) arrays, joint position limits [rad].
    v_max : (7,) array, joint velocity limits [rad/s].
    """

    model: "pin.Model"
    data: "pin.Data"
    visual_model: "pin.GeometryModel"
    collision_model: "pin.GeometryModel"
    tcp: int
    q_neutral: np.ndarray
    tau_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    finger_opening: float = field(default=0.0)

    @property
    def nq(self) -> int:
        return self.model.nq

    def tcp_pose(self, q: np.ndarray) -> np.ndarray:
        """TCP pose in the base frame for joint angles ``q`` (7,): (7,) = (q_wxyz, xyz).

        Uses a private Data so it does not disturb ``self.data``.
        """
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, np.asarray(q, dtype=float))
        return se3_to_pose(data.oMf[self.tcp])


def se3_to_pose(M: "pin.SE3") -> np.ndarray:
    """pinocchio SE3 → (7,) = (q_wxyz, xyz), the layout of ``cdsm_casadi.SE3`` points."""
    x, y, z, w = pin.Quaternion(M.rotation).coeffs()
    out = np.empty(7)
    out[0] = w
    out[1:4] = (x, y, z)
    if w < 0.0:
        out[:4] *= -1.0
    out[4:] = M.translation
    return out


def pose_to_se3(p: np.ndarray) -> "pin.SE3":
    """(7,) = (q_wxyz, xyz) → pinocchio SE3 (quaternion normalised)."""
    p = np.asarray(p, dtype=float)
    if p.shape != (7,) or not np.all(np.isfinite(p)):
        raise ValueError(f"pose must be a finite (7,) array (q_wxyz, xyz), got shape {p.shape}")
    n = np.linalg.norm(p[:4])
    if n < 1e-9:
        raise ValueError("pose quaternion has zero norm")
    w, x, y, z = p[:4] / n
    return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), p[4:].copy())


def load_panda(finger_opening: float = 0.0) -> Panda:
    """Load the Panda URDF from ``example-robot-data`` and lock the two finger joints.

    Parameters
    ----------
    finger_opening : float, the (locked) finger joint position in [0, 0.04] m.
    """
    try:
        # optional: the sim extra
        import example_robot_data as erd
    except ImportError as exc:  # pragma: no cover
        raise ImportError("sim needs example-robot-data and example-robot-data-loaders: "
                          "pip install -e '.[sim]'") from exc
    if not 0.0 <= finger_opening <= 0.04:
        raise ValueError(f"finger_opening must lie in [0, 0.04] m, got {finger_opening}")
    robot = erd.load("panda")
    full = robot.model
    q_ref = pin.neutral(full)
    lock = []
    for name in FINGER_JOINTS:
        jid = full.getJointId(name)
        if jid >= full.njoints:
            raise RuntimeError(f"Panda URDF has no joint {show(name)}")
        lock.append(jid)
        q_ref[full.joints[jid].idx_q] = finger_opening
    model, (visual, collision) = pin.buildReducedModel(
        full, [robot.visual_model, robot.collision_model], lock, q_ref)
    if model.nq != 7 or model.nv != 7:
        raise RuntimeError(f"reduced Panda has nq={model.nq}, nv={model.nv}, expected 7")
    names = [model.names[i] for i in range(1, model.njoints)]
    if tuple(names) != ARM_JOINTS:
        raise RuntimeError(f"unexpected Panda joint order {names}")
    if not model.existFrame(TCP_FRAME):
        raise RuntimeError(f"Panda model has no frame {show(TCP_FRAME)}")
    tcp = model.getFrameId(TCP_FRAME)
    q_neutral = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
    return Panda(model=model, data=model.createData(), visual_model=visual,
                 collision_model=collision, tcp=tcp, q_neutral=q_neutral,
                 tau_max=np.array(model.effortLimit, dtype=float).copy(),
                 q_min=np.array(model.lowerPositionLimit, dtype=float).copy(),
                 q_max=np.array(model.upperPositionLimit, dtype=float).copy(),
                 v_max=np.array(model.velocityLimit, dtype=float).copy(),
                 finger_opening=finger_opening)
