"""Demonstrations straight from ROS bags, with no ROS installed (``rosbags``, pure Python).

    rec = read_bag("demos_bag/", topic="/tool_pose")                   # PoseStamped, … → SE(3)
    rec = read_bag("demos.bag", tf=("base", "tool"))                   # a frame pair out of /tf
    rec = read_bag("demos.mcap", joints=("j1", "j2", "j3"))            # JointState → ℝ³
    rec = read_bag("demos_bag/", topic="/tool_pose", split="rest:0.01,0.3s")   # several demos

Bags: ROS 2 (a folder with ``metadata.yaml`` and its sqlite3 ``.db3`` or ``.mcap`` files, or one
such file) and ROS 1 (``.bag``), read by ``rosbags.highlevel.AnyReader``.

Sources (one per call):

* ``topic``: ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``, ``TransformStamped``
  or ``nav_msgs/Odometry``: SE(3) poses (``manifold="SO3"``: the orientation only, ``"R3"``: the
  position only);
* ``tf=(parent, child)``: the transform parent → child out of ``/tf`` and ``/tf_static``
  (``tf2_msgs/TFMessage``), the chain composed when the pair is not a direct edge (edges taken
  either way, inverted where needed); sampled at the stamps of the chain's first moving edge,
  the other moving edges interpolated there (linear / slerp; a stamp outside an edge's span is
  dropped, counted); static edges constant;
* ``joints=(a, b, …)``: ``sensor_msgs/JointState`` positions of those joints by name (``topic``
  or the bag's only JointState topic): a DS in joint space, ℝⁿ (``manifold="R<n>"``).

Stamps: the messages' header stamps (``stamps="header"``, the default), or the bag's receive
time (``stamps="receive"``). They must increase strictly within a topic.

Several demos in one bag (``split``): ``"none"`` (one demo, the default), ``"gap:0.5s"`` (cut
where consecutive stamps are more than 0.5 s apart), ``"rest:0.01,0.3s"`` (cut in the rest
periods: speed below 0.01 (m/s for positions, rad/s for rotations, units/s for joints) for at
least 0.3 s, and at silences (an interval over 10× the median); each demo keeps the motion
between two rests and one sample of rest at each end, as demos start and end at rest), ``"windows:FILE"`` (a CSV/text file of ``t0,t1`` rows, seconds
from the source's first stamp). :attr:`Recordings.cuts` says how each demo was cut.

Quaternions arrive as ROS stores them (x, y, z, w); they are put in the library's (w, x, y, z)
order and their sign made continuous (counted in :attr:`Recording.sign_flips`); a quaternion off
norm 1 by more than 1e-2 is an error (within that, re-normalised). Errors
(:class:`~cdsm_casadi.frontends.recordings.RecordingError`) name the bag, the topic, the
message index and its stamp: a missing topic (with the topics there and their types), a message
type that is not a pose, non-increasing stamps, a NaN pose, a bag that cannot be opened (an
unknown storage plugin, a broken file). ``drop_bad=True`` drops NaN samples (counted) instead.

The rollout side: :func:`write_rollout_bag` writes a rollout as ``PoseStamped`` messages and one
``nav_msgs/Path`` to a ROS 2 MCAP bag (Foxglove, RViz: beside the recording).

Layer 7 (front ends). Needs ``rosbags`` ≥ 0.10.9 (MCAP writing; the ``data`` extra: ``pip install
-e ".[data]"``); tested with 0.10.9 and 0.11.9.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core.messages import show
from ..geometry.manifolds import SO3
from .recordings import UNIT_TOL, ColumnConvention, Recording, RecordingError, Recordings, roles

#: message types that carry a pose, and where it is
POSE_TYPES = {
    "geometry_msgs/msg/PoseStamped": ("pose",),
    "geometry_msgs/msg/PoseWithCovarianceStamped": ("pose", "pose"),
    "geometry_msgs/msg/TransformStamped": ("transform",),
    "nav_msgs/msg/Odometry": ("pose", "pose"),
}
TF_TYPE = "tf2_msgs/msg/TFMessage"
JOINT_TYPE = "sensor_msgs/msg/JointState"
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_bag(path) -> bool:
    """A ROS bag: a folder with ``metadata.yaml``, or a ``.bag``, ``.mcap`` or ``.db3`` file."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.suffix.lower() in BAG_SUFFIXES)


@dataclass(frozen=True)
class Cut:
    """How one demo was cut out of a source: ``index``, its first and last stamps ``t0``, ``t1``
    (seconds from the source's first stamp), ``samples``, and ``by`` (``"none"``, ``"gap"``,
    ``"rest"``, ``"window"``)."""

    index: int
    t0: float
    t1: float
    samples: int
    by: str

    def to_dict(self) -> dict:
        return {"index": self.index, "t0": self.t0, "t1": self.t1, "samples": self.samples, "by": self.by}


def _rosbags():
    try:
        # optional: the data extra (rosbags)
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise RecordingError("reading ROS bags needs rosbags: pip install rosbags (or the project's "
                             "data extra, pip install -e '.[data]')") from None
    return AnyReader, Stores, get_typestore


def _open(path: Path):
    AnyReader, Stores, get_typestore = _rosbags()
    target = path.parent if path.suffix.lower() == ".db3" or (path.suffix.lower() == ".mcap"
                                                               and (path.parent / "metadata.yaml").is_file()) else path
    try:
        reader = AnyReader([target], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:             # rosbags raises its own error types per format
        raise RecordingError(f"{path}: cannot open the bag ({type(exc).__name__}: {exc}); ROS 2 bags "
                             "(sqlite3 or MCAP storage) and ROS 1 bags are supported", path) from None
    return reader


def _topics(reader) -> str:
    seen = {}
    for c in reader.connections:
        seen.setdefault(c.topic, c.msgtype)
    return ", ".join(f"{t} ({m})" for t, m in sorted(seen.items())) or "none"


def _stamp_ns(msg, recv_ns: int, stamps: str) -> int:
    if stamps == "receive":
        return int(recv_ns)
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _get(msg, path):
    for a in path:
        msg = getattr(msg, a)
    return msg


def _pose7(p) -> np.ndarray:
    """(x, y, z, qx, qy, qz, qw) of a Pose or a Transform."""
    if hasattr(p, "position"):
        t, q = p.position, p.orientation
    else:
        t, q = p.translation, p.rotation
    return np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w], dtype=float)


def _connections(reader, path, topic, want: Sequence[str]):
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise RecordingError(f"{path}: no topic {topic} in the bag; topics there: {_topics(reader)}", path)
    bad = [c.msgtype for c in conns if c.msgtype not in want]
    if bad:
        raise RecordingError(f"{path}: topic {topic} holds {bad[0]}, not one of {', '.join(want)}", path)
    return conns


def _read_topic(reader, path, topic, stamps):
    """(stamps_ns (N,), rows (N, 7) x y z qx qy qz qw) of a pose topic, in bag order."""
    conns = _connections(reader, path, topic, tuple(POSE_TYPES))
    t, rows = [], []
    for conn, recv, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        t.append(_stamp_ns(msg, recv, stamps))
        rows.append(_pose7(_get(msg, POSE_TYPES[conn.msgtype])))
    return np.array(t, dtype=np.int64), np.array(rows).reshape(-1, 7)


def _read_joints(reader, path, topic, joints, stamps):
    if topic is None:
        found = sorted({c.topic for c in reader.connections if c.msgtype == JOINT_TYPE})
        if len(found) != 1:
            raise RecordingError(f"{path}: give the JointState topic (--topic): the bag has "
                                 f"{len(found)} ({', '.join(found) or 'none'}); topics there: {_topics(reader)}", path)
        topic = found[0]
    conns = _connections(reader, path, topic, (JOINT_TYPE,))
    t, rows = [], []
    for k, (conn, recv, raw) in enumerate(reader.messages(connections=conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        names = list(msg.name)
        missing = [j for j in joints if j not in names]
        if missing:
            raise RecordingError(f"{path}: topic {topic}, message {k} (stamp {_stamp_ns(msg, recv, stamps)} ns): "
                                 f"no joint {missing[0]}; joints there: {', '.join(names)}", path)
        pos = np.asarray(msg.position, dtype=float)
        t.append(_stamp_ns(msg, recv, stamps))
        rows.append([pos[names.index(j)] for j in joints])
    return topic, np.array(t, dtype=np.int64), np.array(rows, dtype=float).reshape(-1, len(joints))


# -- /tf ----------------------------------------------------------------------------------------
def _qmul(a, b):
    """Hamilton product of (x, y, z, w) quaternions, batched."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _qrot(q, v):
    qv = np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
    conj = q * np.array([-1.0, -1.0, -1.0, 1.0])
    return _qmul(_qmul(q, qv), conj)[..., :3]


def _compose(a, b):
    """Rows (x y z qx qy qz qw): a ∘ b (b expressed in a's child frame)."""
    qa, qb = a[..., 3:], b[..., 3:]
    return np.concatenate([a[..., :3] + _qrot(qa, b[..., :3]), _qmul(qa, qb)], axis=-1)


def _invert(a):
    conj = a[..., 3:] * np.array([-1.0, -1.0, -1.0, 1.0])
    return np.concatenate([-_qrot(conj, a[..., :3]), conj], axis=-1)


def _slerp_rows(t, T, rows):
    """Rows of an edge (stamps T, strictly increasing) at times t (inside [T0, T_end])."""
    i = np.clip(np.searchsorted(T, t, side="right") - 1, 0, len(T) - 2) if len(T) > 1 else np.zeros(len(t), int)
    if len(T) == 1:
        return np.repeat(rows[:1], len(t), axis=0)
    u = ((t - T[i]) / (T[i + 1] - T[i]))[:, None]
    p = (1 - u) * rows[i, :3] + u * rows[i + 1, :3]
    q0, q1 = rows[i, 3:], rows[i + 1, 3:].copy()
    d = np.sum(q0 * q1, axis=1)
    q1[d < 0] *= -1
    d = np.abs(d)
    om = np.arccos(np.clip(d, -1.0, 1.0))
    so = np.sin(om)
    small = so < 1e-9
    w0 = np.where(small, 1 - u[:, 0], np.sin((1 - u[:, 0]) * om) / np.where(small, 1.0, so))
    w1 = np.where(small, u[:, 0], np.sin(u[:, 0] * om) / np.where(small, 1.0, so))
    q = w0[:, None] * q0 + w1[:, None] * q1
    return np.concatenate([p, q / np.linalg.norm(q, axis=1, keepdims=True)], axis=1)


def _read_tf(reader, path, parent, child, stamps):
    """(stamps_ns, rows, dropped) of parent → child from /tf and /tf_static."""
    conns = [c for c in reader.connections if c.topic in ("/tf", "/tf_static") and c.msgtype == TF_TYPE]
    if not conns:
        raise RecordingError(f"{path}: no /tf or /tf_static topic (tf2_msgs/TFMessage); topics there: "
                             f"{_topics(reader)}", path)
    edges: dict = {}           # (parent, child) → {"static": bool, "t": [], "rows": []}
    for conn, recv, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        for tr in msg.transforms:
            key = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
            e = edges.setdefault(key, {"static": conn.topic == "/tf_static", "t": [], "rows": []})
            e["t"].append(_stamp_ns(tr, recv, stamps))
            e["rows"].append(_pose7(tr.transform))
    parent, child = parent.lstrip("/"), child.lstrip("/")
    # breadth-first search over the undirected frame graph
    nbrs: dict = {}
    for (a, b) in edges:
        nbrs.setdefault(a, []).append((b, (a, b), False))
        nbrs.setdefault(b, []).append((a, (a, b), True))
    prev = {parent: None}
    queue = [parent]
    while queue:
        f = queue.pop(0)
        for g, key, inv in nbrs.get(f, []):
            if g not in prev:
                prev[g] = (f, key, inv)
                queue.append(g)
    if child not in prev:
        frames = sorted(nbrs)
        raise RecordingError(f"{path}: no chain of transforms from {parent} to {child} in /tf and /tf_static; "
                             f"frames there: {', '.join(frames) or 'none'}", path)
    chain = []
    f = child
    while prev[f] is not None:
        g, key, inv = prev[f]
        chain.append((key, inv))
        f = g
    chain.reverse()
    moving = [key for key, _ in chain if not edges[key]["static"]]
    series = {}
    for key, _ in chain:
        e = edges[key]
        T, R = np.array(e["t"], dtype=np.int64), np.array(e["rows"], dtype=float)
        if e["static"]:
            T, R = T[-1:], R[-1:]                   # the latest static transform holds
        elif np.any(np.diff(T) <= 0):
            k = int(np.nonzero(np.diff(T) <= 0)[0][0]) + 1
            raise RecordingError(f"{path}: /tf edge {key[0]} → {key[1]}, message {k}: stamp {int(T[k])} ns is not "
                                 f"after the previous one ({int(T[k - 1])} ns)", path)
        series[key] = (T, R)
    if not moving:
        raise RecordingError(f"{path}: the chain {parent} → {child} is static (/tf_static only): no motion to learn",
                             path)
    t = series[moving[0]][0]
    keep = np.ones(len(t), bool)
    for key in moving[1:]:
        T = series[key][0]
        keep &= (t >= T[0]) & (t <= T[-1])
    t = t[keep]
    rows = np.tile(np.array([0, 0, 0, 0, 0, 0, 1.0]), (len(t), 1))
    for key, inv in chain:
        T, R = series[key]
        r = _slerp_rows(t.astype(float), T.astype(float), R) if len(T) > 1 else np.repeat(R, len(t), axis=0)
        rows = _compose(rows, _invert(r) if inv else r)
    return t, rows, int(np.count_nonzero(~keep))


# -- splitting ----------------------------------------------------------------------------------
_NUM = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"


def parse_split(text: str | None):
    """``none`` | ``gap:S[s]`` | ``rest:V,S[s]`` | ``windows:FILE`` → (kind, args) (``ValueError``)."""
    if text is None or text == "none":
        return ("none", ())
    m = re.fullmatch(rf"gap:{_NUM}s?", text)
    if m:
        return ("gap", (float(m.group(1)),))
    m = re.fullmatch(rf"rest:{_NUM},{_NUM}s?", text)
    if m:
        return ("rest", (float(m.group(1)), float(m.group(2))))
    if text.startswith("windows:") and len(text) > len("windows:"):
        return ("windows", (text[len("windows:"):],))
    raise ValueError(f"split: expected none, gap:SECONDS, rest:SPEED,SECONDS or windows:FILE, got {show(text)}")


def _speed(manifold: str, t: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Per-interval speed (N − 1,): translation (SE3, R3), rotation angle (SO3), joint values."""
    dt = np.diff(t)
    if manifold in ("SE3", "R3") and rows.shape[1] == 7:
        return np.linalg.norm(np.diff(rows[:, :3], axis=0), axis=1) / dt
    if manifold == "SO3":
        q0, q1 = rows[:-1, 3:], rows[1:, 3:]
        return 2 * np.arccos(np.clip(np.abs(np.sum(q0 * q1, axis=1)), 0, 1)) / dt
    return np.linalg.norm(np.diff(rows, axis=0), axis=1) / dt


def _windows(path: Path) -> list[tuple[float, float]]:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise RecordingError(f"split windows: cannot read {path} ({exc.strerror})", path) from None
    out, first = [], True
    for k, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue                                         # blank or a comment
        parts = [p for p in re.split(r"[,\s;]+", line) if p]
        try:
            t0, t1 = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            if first:                                        # a header line
                first = False
                continue
            raise RecordingError(f"split windows {path}, line {k}: expected t0,t1 (seconds), got {show(line)}",
                                 path) from None
        first = False
        if not (np.isfinite(t0) and np.isfinite(t1) and t0 < t1):
            raise RecordingError(f"split windows {path}, line {k}: need t0 < t1, got {show(t0)}, {show(t1)}", path)
        out.append((t0, t1))
    if not out:
        raise RecordingError(f"split windows {path}: no t0,t1 rows", path)
    return out


def split_samples(manifold: str, t: np.ndarray, rows: np.ndarray, split) -> list[tuple[slice, str]]:
    """The demos' index ranges in the samples (t in seconds, increasing) for a parsed ``split``."""
    kind, args = split
    n = len(t)
    if kind == "none":
        return [(slice(0, n), "none")]
    if kind == "gap":
        cut = np.nonzero(np.diff(t) > args[0])[0] + 1
        edges = [0, *cut.tolist(), n]
        return [(slice(a, b), "gap") for a, b in zip(edges[:-1], edges[1:])]
    if kind == "rest":
        v_rest, t_rest = args
        dt = np.diff(t)
        # a silence (the recorder paused: 10× the median sample interval) is never motion: a cut
        silent = dt > 10.0 * float(np.median(dt)) if n > 1 else np.zeros(0, bool)
        still = (_speed(manifold, t, rows) < v_rest) & ~silent   # interval i: samples i → i + 1
        rest = silent.copy()                                  # intervals inside a long-enough rest
        i = 0
        while i < n - 1:
            if still[i]:
                j = i
                while j < n - 1 and still[j]:
                    j += 1
                if t[j] - t[i] >= t_rest:
                    rest[i:j] = True
                i = j
            else:
                i += 1
        out, i = [], 0
        while i < n - 1:
            if rest[i]:
                i += 1
                continue
            j = i
            while j < n - 1 and not rest[j]:
                j += 1
            a = i - 1 if i > 0 and not silent[i - 1] else i   # one sample of rest at each end
            b = j + 1 if j < n - 1 and not silent[j] else j
            out.append((slice(a, b + 1), "rest"))
            i = j
        return out
    out = []
    for t0, t1 in _windows(args[0]):
        idx = np.nonzero((t >= t0) & (t <= t1))[0]
        if idx.size:
            out.append((slice(int(idx[0]), int(idx[-1]) + 1), "window"))
    return out


# -- entry point --------------------------------------------------------------------------------
def _digest(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(f for f in path.iterdir() if f.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def read_bag(path, manifold: str | None = None, *, topic: str | None = None, tf: Sequence[str] | None = None,
             joints: Sequence[str] | None = None, split: str | None = None, stamps: str = "header",
             drop_bad: bool = False, min_samples: int = 3) -> Recordings:
    """Demos from one ROS bag (see the module). manifold: ``SE3`` (default for poses), ``SO3``,
    ``R3`` (poses), ``R<n>`` (joints, the default there). Returns
    :class:`~cdsm_casadi.frontends.recordings.Recordings` whose ``cuts`` say how each demo was cut
    and whose columns are ROS's order (x, y, z, qx, qy, qz, qw; the joint names)."""
    p = Path(path)
    if not is_bag(p):
        raise RecordingError(f"{p}: not a ROS bag (a folder with metadata.yaml, or a .bag, .mcap or .db3 file)", p)
    n_src = sum(v is not None for v in (tf, joints)) + (topic is not None and joints is None)
    if n_src > 1:
        raise ValueError("read_bag: give one source: topic= (a pose topic), tf=(parent, child), or joints= "
                         "(with topic= for the JointState topic, optional); none: the bag's only pose topic")
    if stamps not in ("header", "receive"):
        raise ValueError(f"read_bag: stamps must be 'header' or 'receive', got {show(stamps)}")
    parsed = parse_split(split)
    if joints is not None:
        joints = tuple(joints)
        if not joints or len(set(joints)) != len(joints):
            raise ValueError(f"read_bag: joints must be distinct names, got {show(joints)}")
        manifold = manifold or f"R{len(joints)}"
        if manifold != f"R{len(joints)}":
            raise ValueError(f"read_bag: {len(joints)} joints make a DS on R{len(joints)}, not {manifold}")
    else:
        manifold = manifold or "SE3"
        if manifold not in ("SE3", "SO3", "R3"):
            raise ValueError(f"read_bag: poses make SE3, SO3 (orientation) or R3 (position) demos, not {show(manifold)}")
    if tf is not None:
        tf = tuple(tf)
        if len(tf) != 2 or not all(isinstance(f, str) and f for f in tf):
            raise ValueError(f"read_bag: tf must be (parent, child) frame names, got {show(tf)}")
    reader = _open(p)
    dropped_outside = 0
    try:
        if n_src == 0:                      # no source named: the bag's only pose topic
            found = sorted({c.topic for c in reader.connections if c.msgtype in POSE_TYPES})
            if len(found) != 1:
                raise RecordingError(f"{p}: give the source (--topic, --tf or --joints): the bag has "
                                     f"{len(found)} pose topics; topics there: {_topics(reader)}", p)
            topic = found[0]
        if joints is not None:
            topic, t_ns, rows = _read_joints(reader, p, topic, joints, stamps)
            what = f"topic {topic}"
        elif tf is not None:
            t_ns, rows, dropped_outside = _read_tf(reader, p, tf[0], tf[1], stamps)
            what = f"/tf {tf[0]} → {tf[1]}"
        else:
            t_ns, rows = _read_topic(reader, p, topic, stamps)
            what = f"topic {topic}"
    finally:
        reader.close()
    if len(t_ns) == 0:
        raise RecordingError(f"{p}: {what} has no messages", p)
    # stamps strictly increasing, poses finite
    back = np.nonzero(np.diff(t_ns) <= 0)[0]
    if back.size:
        k = int(back[0]) + 1
        raise RecordingError(f"{p}: {what}, message {k}: stamp {int(t_ns[k])} ns is not after the previous one "
                             f"({int(t_ns[k - 1])} ns); stamps must increase (stamps='receive' uses the bag's "
                             "receive times)", p)
    bad = ~np.all(np.isfinite(rows), axis=1)
    msg_idx = np.arange(len(t_ns))          # each sample's message index in the source (kept past drops)
    dropped = []
    if bad.any():
        k = int(np.nonzero(bad)[0][0])
        if not drop_bad:
            raise RecordingError(f"{p}: {what}, message {k} (stamp {int(t_ns[k])} ns): not finite "
                                 f"({', '.join(show(float(v)) for v in rows[k])}); --drop-bad drops such samples", p)
        dropped = [(int(i), "not finite") for i in np.nonzero(bad)[0]]
        t_ns, rows, msg_idx = t_ns[~bad], rows[~bad], msg_idx[~bad]
    quat = rows.shape[1] == 7 and manifold in ("SE3", "SO3")
    renorm = 0
    if quat:
        nq = np.linalg.norm(rows[:, 3:], axis=1)
        off = np.abs(nq - 1.0) > UNIT_TOL
        if off.any():
            k = int(np.nonzero(off)[0][0])
            raise RecordingError(f"{p}: {what}, message {k} (stamp {int(t_ns[k])} ns): quaternion "
                                 f"(x, y, z, w) = {', '.join(show(float(v)) for v in rows[k, 3:])} has norm "
                                 f"{nq[k]:.6g}, not 1 (off by more than {UNIT_TOL:g})", p)
        renorm = int(np.count_nonzero(np.abs(nq - 1.0) > 1e-6))
        rows = np.concatenate([rows[:, :3], rows[:, 3:] / nq[:, None]], axis=1)
    t = (t_ns - t_ns[0]).astype(float) * 1e-9
    digest = _digest(p)
    recs, cuts = [], []
    for k, (sl, by) in enumerate(split_samples(manifold, t, rows, parsed)):
        tt, rr = t[sl], rows[sl]
        if len(tt) < min_samples:
            continue
        if manifold == "SE3":
            pts = np.concatenate([rr[:, [6, 3, 4, 5]], rr[:, :3]], axis=1)
        elif manifold == "SO3":
            pts = rr[:, [6, 3, 4, 5]]
        elif manifold == "R3" and rr.shape[1] == 7:
            pts = rr[:, :3]
        else:
            pts = rr
        flips = 0
        if quat:
            q = pts[:, :4]
            dots = np.sum(q[1:] * q[:-1], axis=1)
            sign = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
            flips = int(np.count_nonzero(dots < 0))
            q *= sign[:, None]
            if manifold == "SO3":
                SO3().check_point(q)
        idx = len(recs)
        recs.append(Recording(str(p), digest, pts, tt, msg_idx[sl] + 1,
                              tuple(dropped) if idx == 0 else (), flips, renorm if idx == 0 else 0, idx))
        cuts.append(Cut(idx, float(tt[0]), float(tt[-1]), int(len(tt)), by))
    if not recs:
        raise RecordingError(f"{p}: {what}: split {split} left no demo of {min_samples} or more samples", p)
    if manifold == "SE3":
        conv = ColumnConvention("SE3", ("x", "y", "z", "qx", "qy", "qz", "qw"),
                                ("x", "y", "z", "qx", "qy", "qz", "qw"), "t", "xyzw")
    elif manifold == "SO3":
        conv = ColumnConvention("SO3", ("qx", "qy", "qz", "qw"), ("qx", "qy", "qz", "qw"), "t", "xyzw")
    elif manifold == "R3" and joints is None:
        conv = ColumnConvention("R3", ("x", "y", "z"), ("x", "y", "z"), "t", None)
    else:                                   # the joint columns: named by the joints, R<n>'s roles
        conv = ColumnConvention(manifold, joints, roles(manifold), "t", None)
    source = {"kind": "ros bag", "bag": str(p), "source": what, "stamps": stamps, "split": split or "none",
              "cuts": [c.to_dict() for c in cuts], "samples_outside_tf_spans": dropped_outside}
    return Recordings(manifold, tuple(recs), conv, (str(p),), source=source)


# -- writing a rollout --------------------------------------------------------------------------
def write_rollout_bag(path, points, times, manifold: str = "SE3", topic: str = "/cdsm/rollout",
                      frame_id: str = "world", t0_ns: int = 1_000_000_000) -> Path:
    """A rollout as a ROS 2 bag with MCAP storage (``path``: the bag folder to create, or a name
    ending in ``.mcap`` whose stem names the folder): ``PoseStamped`` on ``topic`` at each sample
    (stamp ``t0_ns`` + times; default 1 s after the epoch: rosbags 0.10 skips messages logged
    at 0) and one ``nav_msgs/Path`` of all of them on ``topic + "/path"``.
    points: SE(3) (N, 7) wxyz + xyz, SO(3) (N, 4) (position 0) or ℝ³ (N, 3) (identity orientation)."""
    _rosbags()
    # optional: the data extra (rosbags)
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    P = np.asarray(points, dtype=float)
    T = np.asarray(times, dtype=float)
    if P.ndim != 2 or T.shape != (P.shape[0],):
        raise ValueError(f"write_rollout_bag: points (N, d) and times (N,), got {P.shape} and {T.shape}")
    if manifold == "SE3":
        q, x = P[:, :4], P[:, 4:]
    elif manifold == "SO3":
        q, x = P, np.zeros((len(P), 3))
    elif manifold == "R3":
        q, x = np.tile([1.0, 0, 0, 0], (len(P), 1)), P
    else:
        raise ValueError(f"write_rollout_bag: SE3, SO3 or R3 rollouts, not {show(manifold)}")
    out = Path(path)
    if out.suffix.lower() == ".mcap":
        out = out.with_suffix("")
    if out.exists():
        raise ValueError(f"write_rollout_bag: {out} exists; choose another name")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    Time, Header = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    Pose, Point, Quat = ts.types["geometry_msgs/msg/Pose"], ts.types["geometry_msgs/msg/Point"], \
        ts.types["geometry_msgs/msg/Quaternion"]
    PoseStamped, PathMsg = ts.types["geometry_msgs/msg/PoseStamped"], ts.types["nav_msgs/msg/Path"]
    msgs = []
    for k in range(len(P)):
        ns = int(t0_ns + round(T[k] * 1e9))
        hdr = Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame_id)
        msgs.append((ns, PoseStamped(header=hdr, pose=Pose(
            position=Point(x=float(x[k, 0]), y=float(x[k, 1]), z=float(x[k, 2])),
            orientation=Quat(x=float(q[k, 1]), y=float(q[k, 2]), z=float(q[k, 3]), w=float(q[k, 0]))))))
    try:
        writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    except TypeError:                    # rosbags < 0.11: no version argument
        writer = Writer(out, storage_plugin=StoragePlugin.MCAP)
    with writer:
        c_pose = writer.add_connection(topic, PoseStamped.__msgtype__, typestore=ts)
        c_path = writer.add_connection(topic + "/path", PathMsg.__msgtype__, typestore=ts)
        for ns, m in msgs:
            writer.write(c_pose, ns, ts.serialize_cdr(m, PoseStamped.__msgtype__))
        end = msgs[-1][0] if msgs else int(t0_ns)
        path_msg = PathMsg(header=msgs[-1][1].header if msgs else Header(stamp=Time(sec=0, nanosec=0),
                                                                             frame_id=frame_id),
                           poses=[m for _, m in msgs])
        writer.write(c_path, end, ts.serialize_cdr(path_msg, PathMsg.__msgtype__))
    return out


__all__ = ["BAG_SUFFIXES", "Cut", "POSE_TYPES", "is_bag", "parse_split", "read_bag", "split_samples",
           "write_rollout_bag"]
