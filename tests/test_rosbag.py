"""ROS bags in (``cdsm fit BAG --topic/--tf/--joints``) and rollouts out (``--out x.mcap``),
with bags written by ``rosbags``' own writers: ROS 2 sqlite3 and MCAP, ROS 1.

The reference: the same samples as CSV through ``read_recordings`` / ``fit_skill`` — the curve
fitted from the bag must equal the CSV one (same samples, same phases: the fit is the same NLP,
so to IPOPT's reproducibility on one machine: bit for bit expected, 1e-9 allowed for the
float formatting of the CSV). The /tf chain is checked against poses composed independently
(scipy's Rotation); the splits against the windows the demos were written in.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags", reason="the data extra (rosbags) is not installed")

from scipy.spatial.transform import Rotation  # noqa: E402

from cdsm_casadi.frontends import cli  # noqa: E402
from cdsm_casadi.frontends.recordings import RecordingError, example_recordings, read_recordings  # noqa: E402
from cdsm_casadi.frontends.rosbag import is_bag, parse_split, read_bag, write_rollout_bag  # noqa: E402
from cdsm_casadi.frontends.skill import fit_skill, load_skill  # noqa: E402

from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS2 = get_typestore(Stores.ROS2_HUMBLE)
TS1 = get_typestore(Stores.ROS1_NOETIC)


def _example_demos():
    """The shipped example's three SE(3) demos: (t (s), rows x y z qx qy qz qw)."""
    out = []
    for f in sorted(example_recordings().glob("demo_*.csv")):
        a = np.loadtxt(f, delimiter=",", skiprows=1)
        out.append((a[:, 0], a[:, 1:]))
    return out


def _stamp(ts, ns):
    return ts.types["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _pose_msg(ts, kind, ns, row, frame="base", child="tool"):
    T = ts.types
    if ts is TS1:
        hdr = T["std_msgs/msg/Header"](seq=0, stamp=_stamp(ts, ns), frame_id=frame)
    else:
        hdr = T["std_msgs/msg/Header"](stamp=_stamp(ts, ns), frame_id=frame)
    pt = T["geometry_msgs/msg/Point"](x=row[0], y=row[1], z=row[2])
    q = T["geometry_msgs/msg/Quaternion"](x=row[3], y=row[4], z=row[5], w=row[6])
    pose = T["geometry_msgs/msg/Pose"](position=pt, orientation=q)
    if kind == "PoseStamped":
        return T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose)
    if kind == "PoseWithCovarianceStamped":
        pc = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        return T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=hdr, pose=pc)
    if kind == "Odometry":
        pc = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        tw = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                               angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36))
        return T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id=child, pose=pc, twist=tw)
    tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=row[0], y=row[1], z=row[2]),
                                          rotation=q)
    return T["geometry_msgs/msg/TransformStamped"](header=hdr, child_frame_id=child, transform=tr)


def write_bag(path, messages, storage="mcap"):
    """A bag of ``messages``: {topic: (msgtype short name or full, [(ns, msg), ...])}, written by
    rosbags' ROS 2 writer (``mcap`` or ``sqlite3`` storage) or its ROS 1 writer (``ros1``)."""
    if storage == "ros1":
        from rosbags.rosbag1 import Writer
        w = Writer(path)
        ts = TS1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        try:
            w = Writer(path, version=9, storage_plugin=plugin)
        except TypeError:
            w = Writer(path, storage_plugin=plugin)
        ts = TS2
    with w:
        conns = {t: w.add_connection(t, mt, typestore=ts) for t, (mt, _) in messages.items()}
        allm = sorted((ns, t, m) for t, (_, ms) in messages.items() for ns, m in ms)
        for ns, t, m in allm:
            mt = messages[t][0]
            data = ts.serialize_ros1(m, mt) if storage == "ros1" else ts.serialize_cdr(m, mt)
            w.write(conns[t], ns, data)
    return path


def _concat(demos, rest=0.5, silence=1.0, rate=50.0, t0_ns=1_700_000_000_000_000_000):
    """The demos one after another as a recorder would hold them: each demo's first pose held
    ``rest`` s, the demo, its last pose held ``rest`` s (at ``rate``), then ``silence`` s without
    messages (the operator moving back, not recorded): (stamps ns, rows, windows [(t0, t1)] of
    the demos' own samples, in s from the first stamp)."""
    ts, rows, wins, t = [], [], [], 0.0
    n_rest = int(round(rest * rate))
    for tt, rr in demos:
        ts.extend(t + np.arange(n_rest) / rate)
        rows.extend([rr[0]] * n_rest)
        t += n_rest / rate
        start = t
        ts.extend(t + tt - tt[0])
        rows.extend(rr)
        t += tt[-1] - tt[0]
        wins.append((start, t))
        ts.extend(t + (np.arange(n_rest) + 1) / rate)
        rows.extend([rr[-1]] * n_rest)
        t += n_rest / rate + silence
    ns = t0_ns + np.round(np.array(ts) * 1e9).astype(np.int64)
    return ns, np.array(rows), wins


def _pose_bag(tmp_path, storage="mcap", kind="PoseStamped", topic="/tool_pose", demos=None, rest=0.5, name="b"):
    demos = demos if demos is not None else _example_demos()
    ns, rows, wins = _concat(demos, rest)
    ts = TS1 if storage == "ros1" else TS2
    mt = {"PoseStamped": "geometry_msgs/msg/PoseStamped", "Odometry": "nav_msgs/msg/Odometry",
          "TransformStamped": "geometry_msgs/msg/TransformStamped",
          "PoseWithCovarianceStamped": "geometry_msgs/msg/PoseWithCovarianceStamped"}[kind]
    path = tmp_path / (f"{name}.bag" if storage == "ros1" else name)
    write_bag(path, {topic: (mt, [(int(n), _pose_msg(ts, kind, n, r)) for n, r in zip(ns, rows)])}, storage)
    return path, ns, rows, wins


# -- reading ------------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
@pytest.mark.parametrize("kind", ["PoseStamped", "Odometry", "TransformStamped", "PoseWithCovarianceStamped"])
def test_pose_topics_read_back(tmp_path, storage, kind):
    """Every pose type, every storage: the samples and stamps come back, xyzw → wxyz, with the
    quaternion signs continuous."""
    demos = [(t, r) for t, r in _example_demos()[:1]]
    path, ns, rows, _ = _pose_bag(tmp_path, storage, kind, demos=demos, rest=0.0)
    assert is_bag(path)
    rec = read_bag(path, topic="/tool_pose")
    (r,) = rec.recordings
    q = rows[:, [6, 3, 4, 5]]
    want = np.concatenate([q / np.linalg.norm(q, axis=1, keepdims=True), rows[:, :3]], axis=1)   # re-normalised
    sign = np.sign(np.sum(r.points[:, :4] * want[:, :4], axis=1))
    np.testing.assert_allclose(r.points, np.concatenate([want[:, :4] * sign[:, None], want[:, 4:]], axis=1),
                               rtol=0, atol=1e-12)
    assert np.all(np.sum(r.points[1:, :4] * r.points[:-1, :4], axis=1) > 0)
    np.testing.assert_allclose(r.times, (ns - ns[0]) * 1e-9, rtol=0, atol=1e-12)
    assert rec.columns.quat == "xyzw" and rec.manifold == "SE3"


def test_split_by_rest_gap_and_windows(tmp_path):
    """Three demos in one bag, each held at rest 0.5 s before and after, 1 s of silence between
    them: split by rest, by gaps and by explicit windows all give the three demos back."""
    path, ns, rows, wins = _pose_bag(tmp_path)
    rec = read_bag(path, topic="/tool_pose", split="rest:0.005,0.3s")
    assert len(rec.recordings) == 3
    for r, (t0, t1), (tt, rr) in zip(rec.recordings, wins, _example_demos()):
        assert r.times[0] <= t0 + 0.05 and r.times[-1] >= t1 - 0.05          # the motion inside, ± a sample
        assert r.times[-1] - r.times[0] <= (t1 - t0) + 0.1                   # one sample of rest at most
    assert [c["by"] for c in rec.source["cuts"]] == ["rest"] * 3
    # gaps: no rest samples, 1 s of silence between demos
    demos = _example_demos()
    ns2, rows2 = [], []
    t = 1_700_000_000_000_000_000
    for tt, rr in demos:
        ns2.extend(t + np.round((tt - tt[0]) * 1e9).astype(np.int64))
        rows2.extend(rr)
        t = ns2[-1] + 1_000_000_000
    gp = tmp_path / "gaps"
    write_bag(gp, {"/p": ("geometry_msgs/msg/PoseStamped",
                          [(int(n), _pose_msg(TS2, "PoseStamped", n, r)) for n, r in zip(ns2, rows2)])})
    rec = read_bag(gp, topic="/p", split="gap:0.5s")
    assert [len(r.points) for r in rec.recordings] == [len(d[0]) for d in demos]
    wf = tmp_path / "windows.csv"
    wf.write_text("t0,t1\n" + "\n".join(f"{a - 1e-6},{b + 1e-6}" for a, b in wins) + "\n")   # ns stamps
    rec = read_bag(path, topic="/tool_pose", split=f"windows:{wf}")
    assert [len(r.points) for r in rec.recordings] == [len(d[0]) for d in demos]


def test_tf_chain_with_a_static_edge(tmp_path):
    """/tf: base → tool moving (the demo), /tf_static: world → base. ``tf=(world, tool)``
    composes them, ``tf=(tool, world)`` inverts; checked against scipy's composition."""
    (tt, rr), = _example_demos()[:1]
    ns = 1_000_000_000 + np.round((tt - tt[0]) * 1e9).astype(np.int64)
    T = TS2.types
    static = np.array([0.5, -0.2, 0.8, *Rotation.from_euler("zyx", [0.3, -0.2, 0.1]).as_quat()])

    def tfmsg(n, pairs):
        trs = [_pose_msg(TS2, "TransformStamped", n, row, frame=a, child=b) for (a, b), row in pairs]
        return T["tf2_msgs/msg/TFMessage"](transforms=trs)

    path = tmp_path / "tf"
    write_bag(path, {"/tf": ("tf2_msgs/msg/TFMessage", [(int(n), tfmsg(n, [(("base", "tool"), r)]))
                                                          for n, r in zip(ns, rr)]),
                     "/tf_static": ("tf2_msgs/msg/TFMessage", [(int(ns[0]), tfmsg(ns[0], [(("world", "base"),
                                                                                            static)]))])})
    Rs, ps = Rotation.from_quat(static[3:]), static[:3]
    Rt = Rotation.from_quat(rr[:, 3:])
    want_p = ps + Rs.apply(rr[:, :3])
    want_q = (Rs * Rt).as_quat()
    (r,) = read_bag(path, tf=("world", "tool")).recordings
    np.testing.assert_allclose(r.points[:, 4:], want_p, rtol=0, atol=1e-12)
    dots = np.abs(np.sum(r.points[:, [1, 2, 3, 0]] * want_q, axis=1))
    np.testing.assert_allclose(dots, 1.0, rtol=0, atol=1e-12)
    (ri,) = read_bag(path, tf=("tool", "world")).recordings
    inv = (Rs * Rt).inv()
    np.testing.assert_allclose(ri.points[:, 4:], -inv.apply(want_p), rtol=0, atol=1e-12)
    with pytest.raises(RecordingError, match="no chain of transforms from world to gripper"):
        read_bag(path, tf=("world", "gripper"))


def test_joint_states(tmp_path):
    """JointState → a DS in joint space (R<n>), joints picked by name in any order."""
    T = TS2.types
    t = np.linspace(0.0, 2.0, 101)
    q = np.stack([np.sin(t), np.cos(t), t ** 2, 0.5 * t], axis=1)
    msgs = [(int(1e9 + k * 2e7), T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=_stamp(TS2, int(1e9 + k * 2e7)), frame_id=""),
        name=["d", "a", "c", "b"], position=q[k, [3, 0, 2, 1]], velocity=np.zeros(0), effort=np.zeros(0)))
        for k in range(len(t))]
    path = write_bag(tmp_path / "js", {"/joint_states": ("sensor_msgs/msg/JointState", msgs)})
    rec = read_bag(path, joints=("a", "b", "c"))
    assert rec.manifold == "R3"
    np.testing.assert_array_equal(rec.recordings[0].points, q[:, :3])
    rec = read_bag(path, joints=("a", "b", "c", "d"))
    assert rec.manifold == "R4" and rec.columns.names == ("a", "b", "c", "d")
    with pytest.raises(RecordingError, match="no joint e; joints there: d, a, c, b"):
        read_bag(path, joints=("a", "e"))


def test_bad_bags_are_named(tmp_path):
    path, ns, rows, _ = _pose_bag(tmp_path, demos=_example_demos()[:1], rest=0.0)
    with pytest.raises(RecordingError, match=r"no topic /nope in the bag; topics there: /tool_pose "
                                             r"\(geometry_msgs/msg/PoseStamped\)"):
        read_bag(path, topic="/nope")
    js = write_bag(tmp_path / "js", {"/js": ("sensor_msgs/msg/JointState", [(1, TS2.types["sensor_msgs/msg/JointState"](
        header=TS2.types["std_msgs/msg/Header"](stamp=_stamp(TS2, 1), frame_id=""), name=["a"],
        position=np.zeros(1), velocity=np.zeros(0), effort=np.zeros(0)))])})
    with pytest.raises(RecordingError, match="topic /js holds sensor_msgs/msg/JointState, not one of"):
        read_bag(js, topic="/js")
    # stamps going back, a NaN pose
    r2 = rows[:20].copy()
    n2 = ns[:20].copy()
    n2[7] = n2[5]
    bad = write_bag(tmp_path / "back", {"/p": ("geometry_msgs/msg/PoseStamped",
                                              [(1_000_000_000 + k, _pose_msg(TS2, "PoseStamped", n, r))
                                               for k, (n, r) in enumerate(zip(n2, r2))])})
    with pytest.raises(RecordingError, match=rf"topic /p, message 7: stamp {int(n2[7])} ns is not after"):
        read_bag(bad, topic="/p")
    r3 = rows[:20].copy()
    r3[4, 0] = np.nan
    nan = write_bag(tmp_path / "nan", {"/p": ("geometry_msgs/msg/PoseStamped",
                                             [(int(n), _pose_msg(TS2, "PoseStamped", n, r)) for n, r in zip(ns[:20], r3)])})
    with pytest.raises(RecordingError, match=rf"topic /p, message 4 \(stamp {int(ns[4])} ns\): not finite"):
        read_bag(nan, topic="/p")
    kept = read_bag(nan, topic="/p", drop_bad=True).recordings[0]
    assert len(kept.points) == 19
    assert list(kept.rows[:5]) == [1, 2, 3, 4, 6] and kept.dropped == ((4, "not finite"),)   # 1-based, the NaN gone
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(RecordingError, match="cannot open the bag"):
        read_bag(junk, topic="/p")
    with pytest.raises(ValueError, match="split: expected none, gap:SECONDS"):
        parse_split("every:3")


# -- the whole path: cdsm fit BAG == cdsm fit CSV -------------------------------------------------
def test_fit_from_bag_equals_fit_from_csv(tmp_path):
    """The example's three demos as one bag (1 s of rest between them, split by rest) and the
    same samples as three CSVs (the bag's cuts written out): the same curve."""
    path, *_ = _pose_bag(tmp_path)
    rec = read_bag(path, topic="/tool_pose", split="rest:0.005,0.3s")
    folder = tmp_path / "csv"
    folder.mkdir()
    for k, r in enumerate(rec.recordings):
        rows = np.concatenate([r.points[:, 4:], r.points[:, [1, 2, 3, 0]]], axis=1)
        np.savetxt(folder / f"demo_{k}.csv", np.column_stack([r.times, rows]), delimiter=",",
                   header="t,x,y,z,qx,qy,qz,qw", comments="", fmt="%.17g")
    a = fit_skill(path, None, tmp_path / "from_bag", topic="/tool_pose", split="rest:0.005,0.3s",
                  report=False, evaluator=False)
    b = fit_skill(folder, "SE3", tmp_path / "from_csv", report=False, evaluator=False)
    np.testing.assert_allclose(a.curve.to_vector(), b.curve.to_vector(), rtol=0, atol=1e-9)
    info = json.loads((tmp_path / "from_bag" / "skill.json").read_text())
    assert info["source"]["kind"] == "ros bag" and len(info["source"]["cuts"]) == 3


def test_cli_fit_bag_and_rollout_to_mcap(tmp_path, capsys):
    """``cdsm fit BAG --topic … --split …`` then ``cdsm rollout SKILL --out r.mcap``: the bag it
    writes reads back (PoseStamped samples equal the CSV rollout's rows)."""
    path, *_ = _pose_bag(tmp_path)
    skill = tmp_path / "skill"
    assert cli.main(["fit", str(path), "--topic", "/tool_pose", "--split", "rest:0.005,0.3s", "--out", str(skill),
                     "--no-report", "--no-evaluator", "--quiet"]) == 0
    start = "0.2,0.3,0.45,-0.44,-0.852,0.0687,0.2747"
    assert cli.main(["rollout", str(skill), "--from", start, "--steps", "50", "--out", str(tmp_path / "r.csv"),
                     "--python", "--quiet"]) == 0
    assert cli.main(["rollout", str(skill), "--from", start, "--steps", "50", "--out", str(tmp_path / "r.mcap"),
                     "--python", "--quiet"]) == 0
    back = read_bag(tmp_path / "r", topic="/cdsm/rollout", stamps="header")
    csv = np.loadtxt(tmp_path / "r.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(back.recordings[0].points[:, 4:], csv[:, 1:4], rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.recordings[0].times, csv[:, 0] - csv[0, 0], rtol=0, atol=1e-9)
    model = load_skill(skill)
    assert model.manifold.name.startswith("SE(3)") or "SE3" in type(model.manifold).__name__


def test_rollout_bag_refuses_to_overwrite(tmp_path):
    X = np.tile([1.0, 0, 0, 0, 0, 0, 0], (3, 1))
    write_rollout_bag(tmp_path / "r.mcap", X, np.arange(3) * 0.1)
    with pytest.raises(ValueError, match="exists"):
        write_rollout_bag(tmp_path / "r.mcap", X, np.arange(3) * 0.1)


def test_shipped_example_bag_holds_the_csv_demos(tmp_path):
    """The example bag shipped as package data (``cdsm_casadi/data/se3_reach_bag``): cut at the
    windows its README describes (each demo held 0.5 s at rest before and after, 1 s of silence
    between), its three demos are the CSV
    example's samples; split by rest, the same three demos (each within its window)."""
    from cdsm_casadi.frontends.recordings import example_bag
    _, _, wins = _concat(_example_demos())
    wf = tmp_path / "w.txt"
    wf.write_text("\n".join(f"{a - 1e-6} {b + 1e-6}" for a, b in wins))
    rec = read_bag(example_bag(), topic="/tool_pose", split=f"windows:{wf}")
    csv = read_recordings(example_recordings(), "SE3")
    assert len(rec.recordings) == len(csv.recordings) == 3
    for r, c in zip(rec.recordings, csv.recordings):
        np.testing.assert_allclose(r.points, c.points, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.times - r.times[0], c.times - c.times[0], rtol=0, atol=1e-9)
    rest = read_bag(example_bag(), topic="/tool_pose", split="rest:0.005,0.3s")
    assert len(rest.recordings) == 3
    for r, (a, b) in zip(rest.recordings, wins):
        assert a - 0.041 <= r.times[0] and r.times[-1] <= b + 0.041      # ≤ 2 samples of rest (50 Hz)
    tf = read_bag(example_bag(), tf=("world", "tool"))
    np.testing.assert_allclose(tf.recordings[0].points, read_bag(example_bag(), topic="/tool_pose").recordings[0].points,
                               rtol=0, atol=1e-12)
