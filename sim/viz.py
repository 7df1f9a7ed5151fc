"""meshcat scenes of the dressing simulation: robot, human arm, its SE(3) curve, EE trail, pushes.

Three entry points share one scene builder (:func:`build_scene`):

* :func:`export_html` writes the scene and its animation as one self-contained HTML file
  (meshcat's viewer, the Panda meshes and the animation, all inline; no network needed).
  It needs no meshcat server: the commands are recorded in process (:class:`SceneRecorder`,
  the same scene tree and HTML as the server's ``static_html``), so no process or port is used.
* :func:`open_live` starts a meshcat server (a child process that dies with this one), sends the
  scene, prints the URL and plays the animation in every browser that connects.
* :func:`screenshot` renders an HTML file in headless Chromium (``sim/_chromium.py``).

Conventions: poses are ``(7,)`` arrays, quaternion ``wxyz`` then position ``xyz``, in the robot's
base frame, which is the meshcat world (Z up). Inside the viewer the whole scene hangs under
``/meshcat/scene``, translated so that the middle of what is drawn sits at the origin the
orbit camera turns around.

Scene tree (paths under ``/meshcat/scene``)::

    robot/visuals/<geometry>   Pinocchio visual meshes (pinocchio.visualize.MeshcatVisualizer)
    floor                      grid lines on z = 0 (meshcat's own /Grid is hidden)
    ee/triad                   end-effector pose triad (animated)
    ee/trail                   end-effector path; ee/push_points: trail points while pushed
    floor_path                 a path on the floor (the mobile base's), green
    push/arrow                 an arrow into the end effector while a push is active
    arm/{shoulder,elbow,wrist} spheres; arm/{upper,fore}: cylinders (animated)
    curve/<k>                  snapshot k of the SE(3) curve: magenta tube + pose triads,
                               visible while it is the current curve
    tank/frame                 the energy tank's gauge beside the robot: an outline whose top is
                               the tank's capacity s_max, a tick at the low band (s_max/10)
    tank/level/{ok,low}        its level: a column whose height (a scale track of tank/level) is
                               s(t)/s_max of the gauge, green, red while below the low band
"""
from __future__ import annotations

import base64
import ctypes
import html as _html
import numbers
import os
import pathlib
import re
import signal
import subprocess
import sys
import weakref
from typing import Any, Sequence

import meshcat
import meshcat.geometry as mg
import numpy as np
import pinocchio as pin
import umsgpack
from meshcat.animation import Animation
from meshcat.commands import SetAnimation
from meshcat.servers.tree import SceneTree, find_node, walk
from meshcat.visualizer import ViewerWindow
from pinocchio.visualize import MeshcatVisualizer

from ._chromium import ChromiumNotFound, find_chromium, screenshot  # noqa: F401 (re-exported)
from cdsm_casadi.core.messages import show

__all__ = ["export_html", "open_live", "screenshot", "build_scene", "scene_html", "scene_commands", "tank_fraction",
           "SceneRecorder", "LiveVisualizer", "ChromiumNotFound", "COLORS"]

#: 0xRRGGBB colours of the scene (the curve's magenta is what the visual check looks for)
COLORS = {
    "curve": 0xFF00FF,
    "arm": 0xE0A070,
    "arm_joint": 0xB07040,
    "trail": 0x1F77B4,
    "push": 0xFF7F0E,
    "arrow": 0xD62728,
    "floor": 0xB0B0B0,
    "base_path": 0x2F9E44,
    "tank": 0x37B24D,
    "tank_low": 0xE03131,
    "tank_frame": 0x495057,
}
CURVE_TUBE_RADIUS = 0.01       # m
TRAIL_TUBE_RADIUS = 0.003      # m
FLOOR_PATH_RADIUS = 0.012      # m
ARM_RADIUS = 0.04              # m, upper arm and forearm
ARM_JOINT_RADIUS = 0.05        # m, shoulder, elbow, wrist spheres
EE_TRIAD_SCALE = 0.12          # m
CURVE_TRIAD_SCALE = 0.06       # m
CURVE_TRIADS = 5               # pose triads drawn along each curve snapshot
ARROW_LENGTH = 0.18            # m
MAX_CURVE_SNAPSHOTS = 150      # more snapshots than this are thinned (uniformly in time)
MAX_TRAIL_POINTS = 2000
#: camera direction in the world frame (from the scene centre): in front of the robot (+x), to
#: its right, raised, so that an arm held across in front of it and the robot behind are seen
CAMERA_DIRECTION = np.array([1.0, -0.7, 0.8])
CAMERA_FOV_DEG = 75.0          # meshcat's default PerspectiveCamera (vertical)
ANIMATION_NODE = "~animation"   # under /meshcat/scene, created last: see build_scene
#: the tank's gauge: bottom centre on the floor (world x, y) beside the robot (to its left, past
#: the shoulder: seen upright from the default camera, clear of the robot), height of a full tank, column width
TANK_GAUGE_XY = (0.1, 0.8)
TANK_GAUGE_HEIGHT = 0.4        # m, = s_max
TANK_GAUGE_WIDTH = 0.07        # m
TANK_LOW = 0.1                 # the low band, a share of s_max: the passive controller's default
#                                tank band δ = s_max/10, where its draw from the tank fades out
TANK_MIN_SCALE = 1e-3          # an empty (or indebted) tank's column: flat, not a zero scale


# -- input validation ----------------------------------------------------------------------
def _array(name, a, shape: Sequence[int | None]) -> np.ndarray:
    """float64 array of the given shape (None: any length), finite, or a ValueError naming it."""
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: not a numeric array ({e})") from None
    want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and d != s for d, s in zip(arr.shape, shape)):
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: non-finite value at index {tuple(int(i) for i in bad)}")
    return arr


def _unit_quaternions(name, poses: np.ndarray) -> np.ndarray:
    """Poses with normalised quaternions; a zero quaternion is an error."""
    n = np.linalg.norm(poses[..., :4], axis=-1)
    if np.any(n < 1e-9):
        bad = np.argwhere(n < 1e-9)[0]
        raise ValueError(f"{name}: zero quaternion at index {tuple(int(i) for i in bad)}")
    out = np.array(poses)
    out[..., :4] /= n[..., None]
    return out


def _times(name, t) -> np.ndarray:
    t = _array(name, t, (None,))
    if t.size == 0:
        raise ValueError(f"{name}: empty")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"{name}: must be strictly increasing (t[{i}]={t[i]}, "
                         f"t[{i + 1}]={t[i + 1]})")
    return t


def _validate(model, visual_model, t, q, ee, curve, keypoints, pushes, fps,
              floor_path=None, tank=None) -> dict[str, Any]:
    if not isinstance(model, pin.Model):
        raise TypeError(f"model: expected a pinocchio.Model, got {type(model).__name__}")
    if not isinstance(visual_model, pin.GeometryModel):
        raise TypeError(f"visual_model: expected a pinocchio.GeometryModel, got "
                        f"{type(visual_model).__name__}")
    t = _times("t", t)
    n = t.size
    q = _array("q", q, (n, model.nq))
    out: dict[str, Any] = {"t": t, "q": q}
    out["ee"] = None if ee is None else _unit_quaternions("ee", _array("ee", ee, (n, 7)))
    if curve is None:
        out["curve_t"], out["curve"] = None, None
    elif isinstance(curve, tuple):
        if len(curve) != 2:
            raise ValueError("curve: expected an (M, 7) array or a tuple (curve_t, curve_poses)")
        ct = _times("curve_t", curve[0])
        cp = _array("curve_poses", curve[1], (ct.size, None, 7))
        if cp.shape[1] < 2:
            raise ValueError(f"curve_poses: need at least 2 poses per snapshot, got {cp.shape[1]}")
        out["curve_t"], out["curve"] = ct, _unit_quaternions("curve_poses", cp)
    else:
        cp = _array("curve", curve, (None, 7))
        if cp.shape[0] < 2:
            raise ValueError(f"curve: need at least 2 poses, got {cp.shape[0]}")
        out["curve_t"] = np.array([t[0]])
        out["curve"] = _unit_quaternions("curve", cp)[None]
    out["keypoints"] = None if keypoints is None else _array("keypoints", keypoints, (n, 3, 3))
    out["pushes"] = [_push(i, p) for i, p in enumerate(pushes)]
    out["floor_path"] = None if floor_path is None else _array("floor_path", floor_path, (None, 2))
    out["tank"] = None if tank is None else _tank(tank)
    if out["pushes"] and out["ee"] is None:
        raise ValueError("pushes: marking pushes needs the end-effector poses (ee)")
    if isinstance(fps, bool) or not (isinstance(fps, numbers.Real) and np.isfinite(fps)
                                     and fps > 0):
        raise ValueError(f"fps: expected a positive number, got {show(fps)}")
    out["fps"] = float(fps)   # a plain float: it goes into the msgpack'd animation clip
    return out


def _tank(tank) -> tuple[np.ndarray, np.ndarray, float]:
    if not isinstance(tank, tuple) or len(tank) != 3:
        raise ValueError("tank: expected a tuple (t, level, tank_max)")
    tt = _times("tank t", tank[0])
    level = _array("tank level", tank[1], (tt.size,))
    cap = float(_array("tank_max", tank[2], ()))
    if not cap > 0:
        raise ValueError(f"tank_max: expected a positive number, got {show(cap)}")
    return tt, level, cap


def _push(i, p) -> dict[str, Any]:
    if not isinstance(p, dict) or not {"t0", "t1", "wrench"} <= set(p):
        raise ValueError(f"pushes[{i}]: expected a dict with keys 't0', 't1', 'wrench'")
    t0 = float(_array(f"pushes[{i}]['t0']", p["t0"], ()))
    t1 = float(_array(f"pushes[{i}]['t1']", p["t1"], ()))
    if t1 < t0:
        raise ValueError(f"pushes[{i}]: t1 = {t1} is before t0 = {t0}")
    w = _array(f"pushes[{i}]['wrench']", p["wrench"], (6,))
    return {"t0": t0, "t1": t1, "wrench": w}


# -- small geometry helpers -----------------------------------------------------------------
def _rotation_wxyz(qs: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions wxyz → (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(qs, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _homogeneous(pose: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation_wxyz(pose[:4])
    T[:3, 3] = pose[4:]
    return T


def _y_to(d: np.ndarray) -> np.ndarray:
    """A rotation taking +Y (the axis of three.js cylinders) to the unit vector d."""
    y = np.array([0.0, 1.0, 0.0])
    c = float(np.dot(y, d))
    v = np.cross(y, d)
    s2 = float(np.dot(v, v))
    if s2 < 1e-18:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * ((1 - c) / s2)


def _resample(t: np.ndarray, y: np.ndarray, tf: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of samples y (N, ...) at times t onto times tf."""
    if t.size == 1:
        return np.repeat(y[:1], tf.size, axis=0)
    i = np.clip(np.searchsorted(t, tf, side="right") - 1, 0, t.size - 2)
    a = np.clip((tf - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
    a = a.reshape((-1,) + (1,) * (y.ndim - 1))
    return (1 - a) * y[i] + a * y[i + 1]


def _resample_poses(t, poses, tf):
    """Poses: positions linear, quaternions normalised linear after a hemisphere-continuity pass."""
    qs = np.array(poses[:, :4])
    for k in range(1, len(qs)):
        if np.dot(qs[k], qs[k - 1]) < 0:
            qs[k] = -qs[k]
    out = _resample(t, np.concatenate([qs, poses[:, 4:]], axis=1), tf)
    out[:, :4] /= np.linalg.norm(out[:, :4], axis=1, keepdims=True)
    return out


class _MeshGeometry(mg.Geometry):
    """Indexed triangle mesh with vertex normals (meshcat's TriangularMeshGeometry has none,
    which leaves lit materials black)."""

    def __init__(self, vertices, normals, faces):
        super().__init__()
        self.vertices = np.asarray(vertices, np.float32)
        self.normals = np.asarray(normals, np.float32)
        self.faces = np.asarray(faces, np.uint32)

    def lower(self, object_data):
        return {"uuid": self.uuid, "type": "BufferGeometry", "data": {
            "attributes": {"position": mg.pack_numpy_array(self.vertices.T),
                           "normal": mg.pack_numpy_array(self.normals.T)},
            "index": mg.pack_numpy_array(self.faces.T)}}


def _tube(points: np.ndarray, radius: float, sides: int = 8):
    """A tube mesh (vertices, normals, faces) around the polyline points (M, 3)."""
    m = len(points)
    tang = np.gradient(points, axis=0)
    nt = np.linalg.norm(tang, axis=1, keepdims=True)
    tang = np.where(nt > 1e-12, tang / np.maximum(nt, 1e-12), [[0.0, 0.0, 1.0]])
    # parallel-transported normal along the polyline (no twisting at inflections)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n0 = np.cross(tang[0], ref)
    n0 /= np.linalg.norm(n0)
    normals = np.empty((m, 3))
    normals[0] = n0
    for k in range(1, m):
        v = normals[k - 1] - np.dot(normals[k - 1], tang[k]) * tang[k]
        nv = np.linalg.norm(v)
        normals[k] = v / nv if nv > 1e-12 else normals[k - 1]
    binormals = np.cross(tang, normals)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = (np.cos(ang)[None, :, None] * normals[:, None]
            + np.sin(ang)[None, :, None] * binormals[:, None])
    verts = points[:, None] + radius * ring
    idx = np.arange(m * sides).reshape(m, sides)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    return verts.reshape(-1, 3), ring.reshape(-1, 3), faces


def _triads(poses: np.ndarray, scale: float):
    """LineSegments object with one RGB triad per pose (n, 7)."""
    R = _rotation_wxyz(poses[:, :4])
    p = poses[:, 4:]
    pos, col = [], []
    for axis, (c0, c1) in enumerate([((1, 0, 0), (1, 0.6, 0)), ((0, 1, 0), (0.6, 1, 0)),
                                     ((0, 0, 1), (0, 0.6, 1))]):
        pos += [p, p + scale * R[:, :, axis]]
        col += [np.tile(c0, (len(p), 1)), np.tile(c1, (len(p), 1))]
    # interleave start/end per segment
    P = np.stack(pos, 0).reshape(3, 2, len(p), 3).transpose(2, 0, 1, 3).reshape(-1, 3)
    C = np.stack(col, 0).reshape(3, 2, len(p), 3).transpose(2, 0, 1, 3).reshape(-1, 3)
    return mg.LineSegments(mg.PointsGeometry(P.T.astype(np.float32), C.T.astype(np.float32)),
                           mg.LineBasicMaterial(vertexColors=True, linewidth=2))


def _phong(color: int, **kw):
    return mg.MeshPhongMaterial(color=color, **kw)


# -- the scene -------------------------------------------------------------------------------
def _robot_points(model, q_frames: np.ndarray) -> np.ndarray:
    """World positions of all joints over the given configurations (for the camera framing)."""
    data = model.createData()
    pts = []
    for qk in q_frames:
        pin.forwardKinematics(model, data, qk)
        pts += [np.array(data.oMi[j].translation) for j in range(model.njoints)]
    return np.array(pts)


def _fit_camera(pts: np.ndarray, direction: np.ndarray, fill: float = 0.6,
                aspect: float = 1.25) -> np.ndarray:
    """Camera position (relative to the look-at point, the origin) along ``direction``, as close
    as keeps every point within ``fill`` of the half-width and half-height of a view of the
    given aspect (wider windows get more margin). Bisection on the distance."""
    f = -np.asarray(direction, float) / np.linalg.norm(direction)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    tan = np.tan(np.radians(CAMERA_FOV_DEG) / 2)
    radius = max(float(np.max(np.linalg.norm(pts, axis=1))), 0.2)

    def fits(d):
        v = pts + d * f    # points relative to a camera at −d·f
        depth = v @ f
        if np.any(depth < 0.1):
            return False
        return bool(np.all(np.abs(v @ r) <= fill * tan * aspect * depth)
                    and np.all(np.abs(v @ u) <= fill * tan * depth))

    near, far = 0.0, 4.0 * radius / np.sin(np.arctan(tan)) + 1.0
    for _ in range(40):
        mid = 0.5 * (near + far)
        near, far = (near, mid) if fits(mid) else (mid, far)
    return -far * f


def build_scene(vis, model, visual_model, t, q, *, ee=None, curve=None, keypoints=None,
                pushes=(), fps=30, title="", floor_path=None, tank=None) -> dict[str, Any]:
    """Draw the scene into the meshcat ``vis`` and set its animation; return a summary.

    Arguments as :func:`export_html`. The summary holds ``frames`` (animation frames), ``duration``
    (s), ``center`` (world point at the viewer's origin), ``camera`` (camera position, world),
    ``curve_snapshots`` (drawn) and ``tank`` (the gauge drawn).
    """

    d = _validate(model, visual_model, t, q, ee, curve, keypoints, pushes, fps, floor_path, tank)
    t, q, fps = d["t"], d["q"], d["fps"]
    duration = float(t[-1] - t[0])
    nf = int(np.floor(duration * fps + 1e-9)) + 1
    tf = t[0] + np.arange(nf) / fps
    qf = _resample(t, q, tf)
    eef = None if d["ee"] is None else _resample_poses(t, d["ee"], tf)
    kpf = None if d["keypoints"] is None else _resample(t, d["keypoints"], tf)

    # framing: everything drawn, at all times
    pts = [_robot_points(model, qf[:: max(1, nf // 20)])]   # joint origins
    if d["ee"] is not None:
        pts.append(d["ee"][:, 4:])
    if d["curve"] is not None:
        pts.append(d["curve"][..., 4:].reshape(-1, 3))
    if d["keypoints"] is not None:
        pts.append(d["keypoints"].reshape(-1, 3))
    if d["floor_path"] is not None:
        pts.append(np.column_stack([d["floor_path"], np.zeros(len(d["floor_path"]))]))
    if d["tank"] is not None:
        pts.append(_tank_corners())
    pts = np.concatenate(pts)
    lo, hi = pts.min(0), pts.max(0)
    center = 0.5 * (lo + hi)
    cam = _fit_camera(pts - center, CAMERA_DIRECTION)

    # viewer settings first: their tree nodes then precede /meshcat in the scene walk
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    # three.js is Y-up: world (x, y, z) is (x, z, -y) in the camera's "rotated" frame
    vis["/Cameras/default/rotated/<object>"].set_property(
        "position", [float(cam[0]), float(cam[2]), float(-cam[1])])
    root = vis["scene"]
    T_center = np.eye(4)
    T_center[:3, 3] = -center
    root.set_transform(T_center)

    # floor grid on z = 0 around the scene
    step = 0.25
    gx = np.arange(np.floor((lo[0] - 0.5) / step), np.ceil((hi[0] + 0.5) / step) + 1) * step
    gy = np.arange(np.floor((lo[1] - 0.5) / step), np.ceil((hi[1] + 0.5) / step) + 1) * step
    seg = [[x, gy[0], 0, x, gy[-1], 0] for x in gx] + [[gx[0], y, 0, gx[-1], y, 0] for y in gy]
    seg = np.array(seg, dtype=np.float32).reshape(-1, 3)
    root["floor"].set_object(mg.LineSegments(mg.PointsGeometry(seg.T),
                                             mg.LineBasicMaterial(color=COLORS["floor"])))

    # a path on the floor (the mobile base's), just above the grid
    if d["floor_path"] is not None and len(d["floor_path"]) >= 2:
        fp = d["floor_path"][:: max(1, len(d["floor_path"]) // MAX_TRAIL_POINTS) or 1]
        fp = np.column_stack([fp, np.full(len(fp), 0.005)])
        v, nrm, f = _tube(fp, FLOOR_PATH_RADIUS, sides=6)
        root["floor_path"].set_object(mg.Mesh(_MeshGeometry(v, nrm, f), _phong(COLORS["base_path"])))

    # robot: pinocchio's meshcat loader (meshes, colours, scale), then keyframes of oMg
    viz = MeshcatVisualizer(model, None, visual_model)
    viz.initViewer(viewer=root)
    viz.loadViewerModel(rootNodeName="robot")
    viz.display(qf[0])
    gdata = visual_model.createData()
    data = model.createData()
    anim = Animation(default_framerate=fps)
    names = [g.name for g in visual_model.geometryObjects]
    # keyframes hold position and quaternion; a mesh scale other than 1 needs its own track
    scales = {gi: [float(v) for v in g.meshScale] for gi, g in
              enumerate(visual_model.geometryObjects) if not np.allclose(g.meshScale, 1.0)}
    for k in range(nf):
        pin.forwardKinematics(model, data, qf[k])
        pin.updateGeometryPlacements(model, data, visual_model, gdata)
        with anim.at_frame(root, k) as frame:
            for gi, name in enumerate(names):
                node = frame[f"robot/visuals/{name}"]
                node.set_transform(gdata.oMg[gi].homogeneous)
                if gi in scales:
                    node.set_property("scale", "vector3", scales[gi])

    # end effector: trail, triad, pushes
    if eef is not None:
        ee_all = d["ee"]
        trail = ee_all[:: max(1, len(ee_all) // MAX_TRAIL_POINTS) or 1, 4:]
        if len(trail) >= 2:
            v, nrm, f = _tube(trail, TRAIL_TUBE_RADIUS, sides=6)
            root["ee/trail"].set_object(mg.Mesh(_MeshGeometry(v, nrm, f), _phong(COLORS["trail"])))
        root["ee/triad"].set_object(_triads(np.array([[1.0, 0, 0, 0, 0, 0, 0]]), EE_TRIAD_SCALE))
        root["ee/triad"].set_transform(_homogeneous(eef[0]))
        for k in range(nf):
            anim.at_frame(root, k)["ee/triad"].set_transform(_homogeneous(eef[k]))
        if d["pushes"]:
            _draw_pushes(root, anim, d["t"], ee_all, tf, eef, d["pushes"])

    # human arm
    if kpf is not None:
        arm = root["arm"]
        for name in ("shoulder", "elbow", "wrist"):
            arm[name].set_object(mg.Sphere(ARM_JOINT_RADIUS), _phong(COLORS["arm_joint"]))
        for name in ("upper", "fore"):
            arm[name].set_object(mg.Cylinder(1.0, ARM_RADIUS), _phong(COLORS["arm"]))
        for k in range(nf):
            frame = anim.at_frame(arm, k)
            _place_arm(frame, kpf[k], animated=True)
        _place_arm(arm, kpf[0], animated=False)

    # the curve: one object per snapshot, visible while current
    n_snap = 0
    if d["curve"] is not None:
        n_snap = _draw_curve(root, anim, d["curve_t"], d["curve"], tf)

    # the energy tank's gauge
    if d["tank"] is not None:
        _draw_tank(root, anim, *d["tank"], tf)

    # the animation last, on a node created last: meshcat's scene walk (what a browser that
    # connects later, and static_html, receive) then sends it after every object it drives,
    # instead of first (the root node's slot). Defensive: with meshcat 0.3.2 an animation sent
    # before the objects was measured to play too, but the viewer binds each clip to the
    # object at its path when the animation is loaded.
    if nf > 1:
        _set_animation_last(root, anim)
    return {"frames": nf, "duration": duration, "center": center, "camera": cam + center,
            "curve_snapshots": n_snap, "tank": d["tank"] is not None, "title": title}


def _place_arm(node, kp: np.ndarray, animated: bool):
    """Spheres at the keypoints (3, 3), cylinders between them. ``node``: the ``arm`` node
    (initial placement) or an animation frame of it (keyframes)."""
    for name, p in zip(("shoulder", "elbow", "wrist"), kp):
        T = np.eye(4)
        T[:3, 3] = p
        node[name].set_transform(T)
    for name, (a, b) in (("upper", (kp[0], kp[1])), ("fore", (kp[1], kp[2]))):
        v = b - a
        length = float(np.linalg.norm(v))
        scale = [1.0, max(length, 1e-6), 1.0]   # unit-height cylinder along its +Y
        T = np.eye(4)
        T[:3, :3] = _y_to(v / length) if length > 1e-9 else np.eye(3)
        T[:3, 3] = 0.5 * (a + b)
        if animated:   # keyframes hold position and quaternion; the length is a scale track
            node[name].set_transform(T)
            node[name].set_property("scale", "vector3", scale)
        else:          # a plain transform is decomposed into position, quaternion and scale
            T[:3, :3] = T[:3, :3] @ np.diag(scale)
            node[name].set_transform(T)


def _draw_pushes(root, anim, t, ee_all, tf, eef, pushes):
    # trail points while pushed (from the full-rate EE samples)
    marks = [ee_all[(t >= p["t0"]) & (t <= p["t1"]), 4:] for p in pushes]
    marks = np.concatenate([m for m in marks if len(m)] or [np.zeros((0, 3))])
    if len(marks):
        marks = marks[:: max(1, len(marks) // 500)]
        rgb = np.array([(COLORS["push"] >> s_) & 0xFF for s_ in (16, 8, 0)]) / 255.0
        # meshcat's PointsMaterial always uses vertex colours: give every point the colour
        root["ee/push_points"].set_object(mg.Points(
            mg.PointsGeometry(marks.T.astype(np.float32),
                              np.tile(rgb, (len(marks), 1)).T.astype(np.float32)),
            mg.PointsMaterial(size=0.015)))
    # one arrow node, its tip at the EE, pointing along the force (torque if no force)
    arrow = root["push/arrow"]
    shaft = ARROW_LENGTH * 0.7
    arrow["shaft"].set_object(mg.Cylinder(shaft, 0.008), _phong(COLORS["arrow"]))
    Ts = np.eye(4)
    Ts[1, 3] = shaft / 2
    arrow["shaft"].set_transform(Ts)
    arrow["head"].set_object(mg.Cylinder(ARROW_LENGTH - shaft, radiusTop=0.0, radiusBottom=0.02),
                             _phong(COLORS["arrow"]))
    Th = np.eye(4)
    Th[1, 3] = shaft + (ARROW_LENGTH - shaft) / 2
    arrow["head"].set_transform(Th)
    arrow.set_property("visible", False)
    for k, tk in enumerate(tf):
        active = [p for p in pushes if p["t0"] <= tk <= p["t1"]]
        frame = anim.at_frame(root, k)["push/arrow"]
        frame.set_property("visible", "boolean", bool(active))
        if active:
            w = active[-1]["wrench"]
            dvec = w[:3] if np.linalg.norm(w[:3]) > 1e-9 else w[3:]
            nd = np.linalg.norm(dvec)
            dvec = dvec / nd if nd > 1e-12 else np.array([0.0, 0.0, -1.0])
            T = np.eye(4)
            T[:3, :3] = _y_to(dvec)
            T[:3, 3] = eef[k, 4:] - ARROW_LENGTH * dvec
            frame.set_transform(T)


def _draw_curve(root, anim, curve_t, curves, tf) -> int:
    # the snapshot current at each animation frame; then only the ones ever current
    cur = np.clip(np.searchsorted(curve_t, tf, side="right") - 1, 0, len(curve_t) - 1)
    shown = np.unique(cur)
    if len(shown) > MAX_CURVE_SNAPSHOTS:
        keep = shown[np.linspace(0, len(shown) - 1, MAX_CURVE_SNAPSHOTS).round().astype(int)]
        cur = keep[np.clip(np.searchsorted(keep, cur, side="right") - 1, 0, len(keep) - 1)]
        shown = np.unique(cur)
    node = root["curve"]
    for s in shown:
        poses = curves[s]
        v, nrm, f = _tube(poses[:, 4:], CURVE_TUBE_RADIUS)
        g = node[str(int(s))]
        g["tube"].set_object(mg.Mesh(_MeshGeometry(v, nrm, f),
                                     _phong(COLORS["curve"], emissive=0x550055)))
        idx = np.linspace(0, len(poses) - 1, CURVE_TRIADS).round().astype(int)
        g["triads"].set_object(_triads(poses[idx], CURVE_TRIAD_SCALE))
        frames_on = np.flatnonzero(cur == s)
        g.set_property("visible", bool(cur[0] == s))
        if len(shown) > 1:
            # discrete keys: on at its first frame, off after its last
            clip = anim.at_frame(node, 0)[str(int(s))]
            clip.set_property("visible", "boolean", bool(cur[0] == s))
            first, last = int(frames_on[0]), int(frames_on[-1])
            if first > 0:
                anim.at_frame(node, first)[str(int(s))].set_property("visible", "boolean", True)
            if last + 1 < len(tf):
                anim.at_frame(node, last + 1)[str(int(s))].set_property("visible", "boolean",
                                                                           False)
    return len(shown)


def _tank_corners() -> np.ndarray:
    """The 8 corners (8, 3) of the gauge's outline (world)."""
    x, y = TANK_GAUGE_XY
    h = TANK_GAUGE_WIDTH / 2
    return np.array([[x + a, y + b, z] for z in (0.0, TANK_GAUGE_HEIGHT) for a in (-h, h) for b in (-h, h)])


def tank_fraction(level: np.ndarray, tank_max: float) -> np.ndarray:
    """The gauge column's height scale: s / s_max, at least TANK_MIN_SCALE (an empty tank's,
    or one in the discrete-time debt below 0, is drawn flat), not capped above (an overfull
    tank shows above the outline)."""
    return np.maximum(np.asarray(level, dtype=float) / tank_max, TANK_MIN_SCALE)


def _draw_tank(root, anim, tt, level, tank_max, tf) -> None:
    """The gauge (see the scene tree): ``tank/level`` sits at the gauge's bottom and carries the
    height as a scale track (z: s/s_max), so its child columns, each a box of the full height
    from z = 0 up, grow from the floor; the green and the red column switch visibility at the
    low band (keys at the switches only)."""
    c = _tank_corners()
    edges = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    seg = [c[i] for e in edges for i in e]
    x, y = TANK_GAUGE_XY
    h = 0.75 * TANK_GAUGE_WIDTH
    z_low = TANK_LOW * TANK_GAUGE_HEIGHT
    seg += [[x - h, y, z_low], [x + h, y, z_low], [x, y - h, z_low], [x, y + h, z_low]]
    root["tank/frame"].set_object(mg.LineSegments(mg.PointsGeometry(np.array(seg, np.float32).T),
                                                  mg.LineBasicMaterial(color=COLORS["tank_frame"], linewidth=2)))
    node = root["tank/level"]
    w = 0.8 * TANK_GAUGE_WIDTH
    Tc = np.eye(4)
    Tc[2, 3] = TANK_GAUGE_HEIGHT / 2
    for name, col in (("ok", COLORS["tank"]), ("low", COLORS["tank_low"])):
        node[name].set_object(mg.Box([w, w, TANK_GAUGE_HEIGHT]), _phong(col, opacity=0.85, transparent=True))
        node[name].set_transform(Tc)
    lf = _resample(tt, level, tf)
    frac, low = tank_fraction(lf, tank_max), lf < TANK_LOW * tank_max
    T0 = np.eye(4)
    T0[:3, 3] = [x, y, 0.0]
    T0[:3, :3] = np.diag([1.0, 1.0, frac[0]])
    node.set_transform(T0)
    node["ok"].set_property("visible", not bool(low[0]))
    node["low"].set_property("visible", bool(low[0]))
    if len(tf) > 1:
        for k in range(len(tf)):
            anim.at_frame(root, k)["tank/level"].set_property("scale", "vector3", [1.0, 1.0, float(frac[k])])
        for k in [0] + [int(i) + 1 for i in np.flatnonzero(low[1:] != low[:-1])]:
            frame = anim.at_frame(node, k)
            frame["ok"].set_property("visible", "boolean", not bool(low[k]))
            frame["low"].set_property("visible", "boolean", bool(low[k]))


class _SetAnimationAt(SetAnimation):
    """meshcat's ``set_animation`` stored on a chosen tree node (the browser ignores the path)."""

    __slots__ = ("node_path",)

    def __init__(self, animation, node_path, play=True, repetitions=1):
        super().__init__(animation, play=play, repetitions=repetitions)
        self.node_path = node_path

    def lower(self):
        out = super().lower()
        out["path"] = self.node_path
        return out


def _set_animation_last(root, anim):
    """Send ``set_animation`` with its tree node created after all objects (see build_scene)."""
    node = root[ANIMATION_NODE]
    root.window.send(_SetAnimationAt(anim, node.path.lower(), play=True, repetitions=1))


# -- recording window: the meshcat server's scene tree, in process ---------------------------
class SceneRecorder:
    """Stands in for meshcat's ``ViewerWindow``: keeps the commands in a scene tree exactly as
    the server does (``meshcat/servers/zmqserver.py``) and writes the static HTML from it, so an
    export needs no server process, no zmq socket and no port."""

    def __init__(self, title: str = ""):
        self.tree = SceneTree()
        self.title = title

    def send(self, command) -> None:
        data = command.lower()
        cmd = data["type"]
        path = [p for p in data["path"].split("/") if p]
        packed = umsgpack.packb(data)
        if cmd == "set_transform":
            find_node(self.tree, path).transform = packed
        elif cmd == "set_object":
            node = find_node(self.tree, path)
            node.object = packed
            node.properties = []
        elif cmd == "set_property":
            find_node(self.tree, path).properties.append(packed)
        elif cmd == "set_animation":
            find_node(self.tree, path).animation = packed
        elif cmd == "delete":
            if path:
                parent = find_node(self.tree, path[:-1])
                parent.pop(path[-1], None)
            else:
                self.tree = SceneTree()
        else:
            raise ValueError(f"SceneRecorder: unsupported meshcat command {show(cmd)}")

    def commands(self) -> list[bytes]:
        """The packed commands in the server's order (tree walk: object, properties, transform,
        animation of each node)."""
        out = []
        for node in walk(self.tree):
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties)
            if node.transform is not None:
                out.append(node.transform)
            if node.animation is not None:
                out.append(node.animation)
        return out

    def get_scene(self) -> str:
        return scene_html(self.commands(), self.title)

    def request_web_url(self) -> str:
        return ""

    def close(self) -> None:
        pass


def scene_html(commands: Sequence[bytes], title: str = "") -> str:
    """One self-contained HTML page: meshcat's viewer (``main.min.js``, inline) and the commands.

    Unlike meshcat's own ``static_html`` (one ``fetch`` of a data URL per command, applied when
    each promise settles), the commands are decoded and applied synchronously, in the tree's
    order, before the first frame is drawn. (The two pages rendered identically in the measured
    cases; this one does not depend on promise order.) Opened as ``scene.html#t=1.5`` (seconds
    from the animation's start) or ``#t=end``, the page holds the animation at that time.
    """
    js = (pathlib.Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text()
    blobs = ",\n".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in commands)
    t = _html.escape(title or "cdsm-casadi scene")
    label = (f'<div id="cdsm-title">{_html.escape(title)}</div>' if title else "")
    return f"""<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{t}</title>
<style>
body {{ margin: 0; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#cdsm-title {{ position: absolute; top: 8px; left: 12px; font: 16px sans-serif; color: #222; }}
</style></head>
<body>
<div id="meshcat-pane"></div>
{label}
<script>
{js}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
(function () {{
  var commands = [
{blobs}
  ];
  for (var i = 0; i < commands.length; i++) {{
    var s = atob(commands[i]);
    var b = new Uint8Array(s.length);
    for (var j = 0; j < s.length; j++) b[j] = s.charCodeAt(j);
    viewer.handle_command_bytearray(b);
  }}
  // "#t=<seconds>" or "#t=end": hold the animation at that time (for screenshots)
  var m = /(?:^#|&)t=([0-9.]+|end)(?:&|$)/.exec(location.hash);
  var a = viewer.animator;
  if (m && a && a.actions.length) {{
    a.pause();
    a.seek(m[1] === "end" ? a.duration : parseFloat(m[1]));
  }}
}})();
</script>
</body>
</html>
"""


def scene_commands(page: str) -> list[dict]:
    """The meshcat commands inlined in a page of :func:`scene_html` (what :func:`export_html`
    writes), decoded, in the page's order: the inverse of :func:`scene_html`, to inspect an
    exported scene. Raises ValueError for a page without the command list."""
    start = page.find("var commands = [")
    end = page.find("];", start)
    if start < 0 or end < 0:
        raise ValueError("scene_commands: not a page of cdsm_casadi.sim.viz.scene_html (no command list)")
    return [umsgpack.unpackb(base64.b64decode(b)) for b in re.findall(r'"([A-Za-z0-9+/=]+)"', page[start:end])]


# -- public entry points -------------------------------------------------------------------
def export_html(path, model, visual_model, t, q, *, ee=None, curve=None, keypoints=None,
                pushes=(), fps=30, title="", floor_path=None, tank=None) -> pathlib.Path:
    """Write the animated scene as one self-contained HTML file; return its path.

    model, visual_model : Pinocchio ``Model`` and ``GeometryModel`` of the robot.
    t : (N,) strictly increasing times, s. q : (N, nq) joint positions.
    ee : (N, 7) end-effector poses (wxyz, xyz) in the base frame: trail and pose triad.
    curve : (M, 7) poses along the SE(3) curve, or ``(curve_t (K,), curve_poses (K, M, 7))``,
        snapshots of a moving curve (each shown from its time until the next one).
    keypoints : (N, 3, 3) shoulder, elbow, wrist positions over time.
    pushes : dicts ``{"t0", "t1", "wrench" (6,) force xyz, torque xyz}``: an arrow into the end
        effector while active and orange points on the trail (needs ``ee``).
    fps : animation frame rate (the trajectory is resampled linearly). title : page title.
    floor_path : (K, 2) points (x, y) drawn as a green path on the floor (the mobile base's).
    tank : ``(t (L,), level (L,), tank_max)``: an energy tank's level over time [J] and its
        capacity, drawn as a gauge beside the robot (``tank/`` in the scene tree).

    Raises ``ValueError``/``TypeError`` naming the offending input (shape, NaN, order).
    """
    path = pathlib.Path(path)
    vis = meshcat.Visualizer(window=SceneRecorder(title))
    build_scene(vis, model, visual_model, t, q, ee=ee, curve=curve, keypoints=keypoints,
                pushes=pushes, fps=fps, title=title, floor_path=floor_path, tank=tank)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(vis.static_html(), encoding="utf-8")
    return path


def open_live(model, visual_model, t, q, *, ee=None, curve=None, keypoints=None, pushes=(),
              fps=30, title="", zmq_url: str | None = None, floor_path=None, tank=None) -> "LiveVisualizer":
    """Start a meshcat server, draw the scene, print its URL; the animation plays in every
    browser that opens it (use the viewer's Animations › play / reset to replay).

    Arguments as :func:`export_html`; ``zmq_url`` connects to a running server instead of
    starting one. Returns a :class:`LiveVisualizer`: ``close()`` (or ``with``) stops the server.
    The server is a child process that also dies with this process, however it ends (Linux:
    ``PR_SET_PDEATHSIG``), so no stray server or port is left.
    """
    window = _OwnedWindow(zmq_url)
    vis = LiveVisualizer(window=window)
    try:
        build_scene(vis, model, visual_model, t, q, ee=ee, curve=curve, keypoints=keypoints,
                    pushes=pushes, fps=fps, title=title, floor_path=floor_path, tank=tank)
    except BaseException:
        vis.close()
        raise
    print(f"meshcat: {title + ' ' if title else ''}{vis.url()}", flush=True)
    return vis


# -- live server ---------------------------------------------------------------------------
def _pdeathsig_hook():
    """A ``preexec_fn`` that makes the child get SIGKILL when this process dies (Linux
    ``PR_SET_PDEATHSIG``), or None where that is not available. libc's ``prctl`` is looked up
    here, before the fork; the child only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def hook():
        prctl(1, int(signal.SIGKILL))     # 1 = PR_SET_PDEATHSIG
        if os.getppid() != parent:        # the parent died before prctl took effect
            os._exit(1)

    return hook


def _start_server() -> tuple[subprocess.Popen, str]:
    """The meshcat zmq server as a child process (its own session, killed when we die)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(pathlib.Path(meshcat.__file__).parents[1])] + [p for p in sys.path if p])
    proc = subprocess.Popen([sys.executable, "-u", "-m", "meshcat.servers.zmqserver"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                            preexec_fn=_pdeathsig_hook())
    try:
        line = ""
        while not line.startswith("zmq_url="):
            raw = proc.stdout.readline()
            if not raw:
                err = proc.stderr.read().decode("utf-8", "replace")[-2000:]
                raise RuntimeError(f"the meshcat server exited (code {proc.wait()}): {err}")
            line = raw.decode("utf-8").strip()
        zmq_url = line.split("=", 1)[1]
        proc.stdout.readline()  # web_url=... (asked for again through zmq)
    except BaseException:
        _stop(proc)
        raise
    return proc, zmq_url


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.kill()
    proc.wait()
    for s in (proc.stdout, proc.stderr):
        if s is not None:
            s.close()


class _OwnedWindow(ViewerWindow):
    """A meshcat ``ViewerWindow`` whose server process this object owns and stops."""

    def __init__(self, zmq_url=None):
        proc = None
        if zmq_url is None:
            proc, zmq_url = _start_server()
        # stops the server on close(), when garbage-collected, and at interpreter exit
        self._finalizer = weakref.finalize(self, _stop, proc)
        try:
            super().__init__(zmq_url=zmq_url, start_server=False, server_args=[])
        except BaseException:
            self.close()
            raise
        self.server_proc = proc   # after ViewerWindow.__init__, which sets it to None

    def close(self):
        sock = getattr(self, "zmq_socket", None)
        if sock is not None:
            sock.close(linger=0)
            self.zmq_socket = None
        self._finalizer()


class LiveVisualizer(meshcat.Visualizer):
    """A ``meshcat.Visualizer`` that owns its server: ``close()`` or ``with`` stops it."""

    __slots__ = ()

    def close(self):
        self.window.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
