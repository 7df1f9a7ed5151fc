"""The meshcat scene of the dressing simulation (``sim/viz.py``).

* Input validation: every bad input names itself in a ``ValueError``/``TypeError``.
* The export: one self-contained HTML page (no network reference), a sane size, the animation
  sent after every object it drives; the energy tank's gauge animated with the recorded levels.
* The visual check: the page rendered in headless Chromium. The robot is found as the pixels that
  change when the same scene is rendered without its meshes, inside the image box where its
  joints project at the last frame; the curve as magenta pixels around the projection of the
  curve snapshot current at the last frame, and none around the earlier snapshot (so the
  animation really ran and switched snapshots). Skipped only when no Chromium is installed; a
  browser that hangs after writing its screenshot is stopped, not waited for (a fake browser
  checks it).
* The live viewer: its server serves the scene, and stops on ``close()`` and when its parent
  process is killed.
"""
from __future__ import annotations

import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")
pytest.importorskip("meshcat")
pytest.importorskip("example_robot_data")

import meshcat  # noqa: E402
import umsgpack  # noqa: E402
from PIL import Image  # noqa: E402

from cdsm_casadi.sim import viz  # noqa: E402

# what the visual check asserts (measured values in the comments: Chromium 150, 1280x800)
SIZE = (1280, 800)
FPS = 20
HTML_MB = (2.0, 40.0)           # Panda meshes inline: 15.2 MB measured
ROBOT_DIFF_MIN = 15000          # pixels changed by the robot's meshes (measured 59.7k)
ROBOT_IN_BOX_MIN = 0.97         # share of them inside the robot's projected box (measured 0.999)
CURVE_PIXELS_MIN = 1000         # magenta pixels near the shown snapshot (measured 3.6k / 5.8k)
STALE_CURVE_PIXELS_MAX = 30     # magenta pixels near the earlier snapshot only (measured 0)
ARROW_PIXELS_MIN = 300          # red pixels of the push arrow at EARLY_T (measured 1.37k)
EARLY_T = 0.45                  # s, a time during the push, before the curve switches
NEAR_PX = 14                    # "near a projected curve point", pixels
BOX_MARGIN, BOX_MARGIN_PX = 0.25, 30   # the robot's meshes reach beyond its joint centres


# -- the robot and a synthetic dressing scene ---------------------------------------------
@pytest.fixture(scope="module")
def panda():
    """(model, visual_model): sim.robot.load_panda() where it exists, else built here."""
    try:
        from cdsm_casadi.sim.robot import load_panda
    except ImportError:
        load_panda = None
    if load_panda is not None:
        p = load_panda()
        return p.model, p.visual_model
    import example_robot_data as erd

    r = erd.load("panda")
    model, (visual, _) = pin.buildReducedModel(r.model, [r.visual_model, r.collision_model],
                                               [8, 9], r.q0)
    return model, visual


def ee_poses(model, q):
    data = model.createData()
    tcp = model.getFrameId("panda_hand_tcp")
    out = []
    for qk in q:
        pin.framesForwardKinematics(model, data, qk)
        M = data.oMf[tcp]
        x, y, z, w = pin.Quaternion(M.rotation).coeffs()
        out.append([w, x, y, z, *M.translation])
    return np.array(out)


def curve_along(points, n=40):
    """(n, 7) poses along the polyline ``points``, gripper z axis pointing along -x."""
    points = np.asarray(points, dtype=float)
    seg = np.linspace(0, len(points) - 1, n)
    i = np.minimum(seg.astype(int), len(points) - 2)
    a = (seg - i)[:, None]
    xyz = (1 - a) * points[i] + a * points[i + 1]
    wxyz = np.tile([np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0], (n, 1))
    return np.hstack([wxyz, xyz])


@pytest.fixture(scope="module")
def scene(panda):
    """A 1.5 s synthetic scene: joint interpolation, an arm in front of the robot, a curve that
    jumps at t = 0.75 s from a stale place (low, to the robot's left) onto the arm, a push."""
    model, _ = panda
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    q1 = q0 + np.array([-0.9, 0.45, 0.0, 0.55, 0.0, -0.2, 0.0])
    t = np.linspace(0.0, 1.5, 31)
    s = (0.5 - 0.5 * np.cos(np.pi * t / t[-1]))[:, None]
    q = (1 - s) * q0 + s * q1
    ee = ee_poses(model, q)
    # like sim.dressing's nominal arm: held across in front of the robot, wrist to its right
    shoulder, elbow, wrist = np.array([0.45, 0.36, 0.25]), np.array([0.5, 0.06, 0.22]), \
        np.array([0.48, -0.19, 0.27])
    kp = np.tile(np.stack([shoulder, elbow, wrist]), (len(t), 1, 1))
    kp[:, 2, 2] += 0.03 * np.sin(2 * np.pi * t / t[-1])      # the wrist moves a little
    current = curve_along([wrist + [0, 0, 0.09], elbow + [0, 0, 0.09], shoulder + [0, 0, 0.09]])
    stale = curve_along([[0.2, -0.45, 0.6], [0.3, -0.5, 0.7], [0.4, -0.55, 0.6]])
    curve = (np.array([0.0, 0.75]), np.stack([stale, current]))
    pushes = [{"t0": 0.3, "t1": 0.6, "wrench": np.array([0.0, 15.0, 0.0, 0.0, 0.0, 0.0])}]
    return dict(t=t, q=q, ee=ee, curve=curve, keypoints=kp, pushes=pushes, fps=FPS,
                title="test scene")


def project(summary, points, size=SIZE):
    """Pixel coordinates (n, 2) of world points as meshcat's default camera sees them
    (three.js PerspectiveCamera, vertical fov 75°, looking at the scene centre, Z up)."""
    w, h = size
    c = np.asarray(summary["camera"]) - summary["center"]
    f = -c / np.linalg.norm(c)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    v = np.asarray(points, dtype=float) - summary["center"] - c
    depth = v @ f
    tan = np.tan(np.radians(viz.CAMERA_FOV_DEG) / 2)
    x = (v @ r) / (depth * tan * (w / h))
    y = (v @ u) / (depth * tan)
    return np.stack([(x + 1) / 2 * w, (1 - y) / 2 * h], axis=1)


def near_mask(px, shape, radius):
    """Boolean image mask of pixels within ``radius`` of the (densified) polyline ``px``."""
    h, w = shape
    dense = []
    for a, b in zip(px[:-1], px[1:]):
        k = int(np.ceil(np.linalg.norm(b - a) / 2)) + 1
        dense.append(a + (b - a) * np.linspace(0, 1, k)[:, None])
    dense = np.concatenate(dense)
    yy, xx = np.mgrid[0:h, 0:w]
    mask = np.zeros((h, w), bool)
    for x, y in dense:
        x0, x1 = int(max(0, x - radius)), int(min(w, x + radius + 1))
        y0, y1 = int(max(0, y - radius)), int(min(h, y + radius + 1))
        if x0 < x1 and y0 < y1:
            sub = (xx[y0:y1, x0:x1] - x) ** 2 + (yy[y0:y1, x0:x1] - y) ** 2 <= radius ** 2
            mask[y0:y1, x0:x1] |= sub
    return mask


def magenta(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 80) & (b > 80) & (g < 0.45 * np.minimum(r, b)) & (np.abs(r - b) < 60)


def red(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 90) & (g < 0.4 * r) & (b < 0.4 * r)


def load_png(path):
    return np.asarray(Image.open(path).convert("RGB"))


# -- validation ----------------------------------------------------------------------------
BAD = {
    "t not increasing": (dict(t=lambda s: s["t"][::-1].copy()), "t: must be strictly increasing"),
    "t with NaN": (dict(t=lambda s: np.where(np.arange(31) == 3, np.nan, s["t"])), "t: non-finite"),
    "q wrong shape": (dict(q=lambda s: s["q"][:, :6]), r"q: expected shape \(31, 7\)"),
    "q with inf": (dict(q=lambda s: np.where(np.arange(7) == 2, np.inf, s["q"])), "q: non-finite"),
    "ee wrong shape": (dict(ee=lambda s: s["ee"][:-1]), r"ee: expected shape \(31, 7\)"),
    "ee zero quaternion": (dict(ee=lambda s: np.hstack([np.zeros((31, 4)), s["ee"][:, 4:]])),
                           "ee: zero quaternion"),
    "curve wrong width": (dict(curve=lambda s: s["curve"][1][1][:, :6]), r"curve: expected shape"),
    "curve one pose": (dict(curve=lambda s: s["curve"][1][1][:1]), "curve: need at least 2"),
    "curve tuple mismatch": (dict(curve=lambda s: (np.array([0.0]), s["curve"][1])),
                             r"curve_poses: expected shape \(1, \*, 7\)"),
    "curve_t not increasing": (dict(curve=lambda s: (np.array([0.5, 0.5]), s["curve"][1])),
                               "curve_t: must be strictly increasing"),
    "keypoints wrong shape": (dict(keypoints=lambda s: s["keypoints"][:, :2]),
                              r"keypoints: expected shape \(31, 3, 3\)"),
    "keypoints NaN": (dict(keypoints=lambda s: s["keypoints"] * np.nan), "keypoints: non-finite"),
    "push without key": (dict(pushes=lambda s: [{"t0": 0.1, "wrench": np.zeros(6)}]),
                         r"pushes\[0\]: expected a dict"),
    "push backwards": (dict(pushes=lambda s: [{"t0": 0.5, "t1": 0.1, "wrench": np.zeros(6)}]),
                       r"pushes\[0\]: t1 = 0.1 is before t0"),
    "push wrench shape": (dict(pushes=lambda s: [{"t0": 0.1, "t1": 0.2, "wrench": np.zeros(3)}]),
                          r"pushes\[0\]\['wrench'\]: expected shape \(6\)"),
    "pushes without ee": (dict(ee=lambda s: None), "pushes: marking pushes needs"),
    "fps zero": (dict(fps=lambda s: 0), "fps: expected a positive number"),
    "tank not a tuple": (dict(tank=lambda s: [s["t"], s["t"], 0.5]), r"tank: expected a tuple \(t, level"),
    "tank level wrong shape": (dict(tank=lambda s: (s["t"], s["t"][:-1], 0.5)),
                               r"tank level: expected shape \(31\)"),
    "tank level NaN": (dict(tank=lambda s: (s["t"], s["t"] * np.nan, 0.5)), "tank level: non-finite"),
    "tank_max zero": (dict(tank=lambda s: (s["t"], s["t"], 0.0)), "tank_max: expected a positive"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_inputs_are_named(case, panda, scene, tmp_path):
    model, visual = panda
    changes, message = BAD[case]
    kw = {k: v for k, v in scene.items() if k not in ("t", "q")}
    t, q = scene["t"], scene["q"]
    for k, f in changes.items():
        if k == "t":
            t = f(scene)
        elif k == "q":
            q = f(scene)
        else:
            kw[k] = f(scene)
    with pytest.raises(ValueError, match=message):
        viz.export_html(tmp_path / "x.html", model, visual, t, q, **kw)
    assert not (tmp_path / "x.html").exists()


def test_bad_model_types(panda, scene, tmp_path):
    model, visual = panda
    with pytest.raises(TypeError, match="model: expected a pinocchio.Model"):
        viz.export_html(tmp_path / "x.html", visual, visual, scene["t"], scene["q"])
    with pytest.raises(TypeError, match="visual_model: expected a pinocchio.GeometryModel"):
        viz.export_html(tmp_path / "x.html", model, model, scene["t"], scene["q"])


def test_geometry_helpers():
    rng = np.random.default_rng(8)
    for d in [*rng.normal(size=(5, 3)), [0, 1, 0], [0, -1, 0], [0, -1, 1e-12]]:
        d = np.asarray(d, float) / np.linalg.norm(d)
        R = viz._y_to(d)
        np.testing.assert_allclose(R @ [0, 1, 0], d, atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    pts = np.stack([np.linspace(0, 1, 9), np.sin(np.linspace(0, 3, 9)), np.zeros(9)], 1)
    verts, normals, faces = viz._tube(pts, 0.02, sides=6)
    assert verts.shape == (54, 3) and normals.shape == (54, 3) and faces.shape == (96, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    # every ring vertex is one radius from its centre point
    np.testing.assert_allclose(np.linalg.norm(verts.reshape(9, 6, 3) - pts[:, None], axis=2),
                               0.02, atol=1e-12)
    q = rng.normal(size=(4, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = viz._rotation_wxyz(q)
    for qk, Rk in zip(q, R):
        np.testing.assert_allclose(Rk, pin.Quaternion(qk[0], *qk[1:]).matrix(), atol=1e-12)


# -- the export ----------------------------------------------------------------------------
def test_recorded_scene_order_and_animation(panda, scene):
    model, visual = panda
    rec = viz.SceneRecorder()
    summary = viz.build_scene(meshcat.Visualizer(window=rec), model, visual, **scene)
    assert summary["frames"] == 31 and summary["duration"] == pytest.approx(1.5)
    assert summary["curve_snapshots"] == 2
    cmds = [umsgpack.unpackb(c) for c in rec.commands()]
    types = [c["type"] for c in cmds]
    assert types[-1] == "set_animation" and types.count("set_animation") == 1
    objects = {c["path"] for c in cmds if c["type"] == "set_object"}
    assert sum(p.startswith("/meshcat/scene/robot/visuals/") for p in objects) == visual.ngeoms
    for p in ("ee/trail", "ee/triad", "ee/push_points", "arm/shoulder", "arm/fore",
              "curve/0/tube", "curve/1/tube", "push/arrow/head"):
        assert "/meshcat/scene/" + p in objects, p
    clips = {a["path"]: a["clip"] for a in cmds[-1]["animations"]}
    tracks = {(p, tr["name"]) for p, c in clips.items() for tr in c["tracks"]}
    for g in visual.geometryObjects:
        assert (f"/meshcat/scene/robot/visuals/{g.name}", ".quaternion") in tracks
    assert ("/meshcat/scene/curve/1", ".visible") in tracks
    assert ("/meshcat/scene/push/arrow", ".visible") in tracks
    assert ("/meshcat/scene/arm/upper", ".scale") in tracks
    # the curve snapshots switch at 0.75 s = frame 15
    vis0 = next(tr for tr in clips["/meshcat/scene/curve/0"]["tracks"] if tr["name"] == ".visible")
    assert [(k["time"], k["value"]) for k in vis0["keys"]] == [(0, True), (15, False)]
    arrow = next(tr for tr in clips["/meshcat/scene/push/arrow"]["tracks"]
                 if tr["name"] == ".visible")
    on = [k["time"] for k in arrow["keys"] if k["value"]]
    assert on == list(range(6, 13))   # 0.3 s … 0.6 s at 20 fps


def test_tank_gauge_animates_the_recorded_levels(panda, scene, tmp_path):
    """``tank=(t, level, tank_max)``: the exported page holds the gauge (outline, green and red
    column) and, in its one animation, the column's height scale s/s_max at every frame — the
    recorded levels interpolated at the frame times (numpy's interp here, the scene's own
    resampling there) — with the red column shown exactly while the level is below s_max/10."""
    model, visual = panda
    tank_max = 0.5
    lt = np.linspace(0.0, 1.5, 151)                        # the tank's own (finer) clock
    level = tank_max * (0.9 - 0.88 * np.sin(np.pi * lt / 1.5) ** 2)   # full → nearly empty → full
    path = viz.export_html(tmp_path / "tank.html", model, visual, **scene, tank=(lt, level, tank_max))
    cmds = viz.scene_commands(path.read_text(encoding="utf-8"))
    objects = {c["path"] for c in cmds if c["type"] == "set_object"}
    for p in ("tank/frame", "tank/level/ok", "tank/level/low"):
        assert "/meshcat/scene/" + p in objects, p
    assert cmds[-1]["type"] == "set_animation"
    clips = {a["path"]: a["clip"] for a in cmds[-1]["animations"]}
    tf = np.arange(31) / FPS                               # the scene's frames: 1.5 s at 20 fps
    want = np.interp(tf, lt, level)
    scale = next(tr for tr in clips["/meshcat/scene/tank/level"]["tracks"] if tr["name"] == ".scale")
    assert [k["time"] for k in scale["keys"]] == list(range(31))
    got = np.array([k["value"] for k in scale["keys"]])
    np.testing.assert_allclose(got[:, :2], 1.0, rtol=0, atol=0)
    np.testing.assert_allclose(got[:, 2] * tank_max, want, rtol=0, atol=1e-12)   # linear interp, exact
    low = want < 0.1 * tank_max
    assert 0 < low.sum() < 31                              # the run dips into the low band and back
    for name, shown in (("low", low), ("ok", ~low)):
        vis = next(tr for tr in clips[f"/meshcat/scene/tank/level/{name}"]["tracks"] if tr["name"] == ".visible")
        keys = [(k["time"], k["value"]) for k in vis["keys"]]
        switches = [0] + [int(i) + 1 for i in np.flatnonzero(shown[1:] != shown[:-1])]
        assert keys == [(i, bool(shown[i])) for i in switches]
    # an empty (or indebted) tank is drawn flat, not with a zero (singular) scale
    assert viz.tank_fraction(np.array([-0.01, 0.0, 0.25]), 0.5).tolist() == [viz.TANK_MIN_SCALE,
                                                                            viz.TANK_MIN_SCALE, 0.5]


def test_export_is_self_contained(panda, scene, tmp_path):
    model, visual = panda
    path = viz.export_html(tmp_path / "scene.html", model, visual, **scene)
    text = path.read_text(encoding="utf-8")
    mb = path.stat().st_size / 1e6
    assert HTML_MB[0] < mb < HTML_MB[1], f"HTML is {mb:.1f} MB"
    assert "<title>test scene</title>" in text and "MeshCat.Viewer" in text
    # nothing to fetch: no external scripts, styles, images or imports
    assert not re.search(r"""<(script|link|img|iframe)[^>]*\s(src|href)\s*=\s*["']?(https?:)?//""",
                         text, re.I)
    assert not re.search(r"""\bimport\s*\(\s*["']https?://""", text)
    assert "fetch(\"http" not in text and "fetch('http" not in text


def test_single_configuration_exports(panda, scene, tmp_path):
    """One sample: a still scene, no animation."""
    model, visual = panda
    rec = viz.SceneRecorder()
    summary = viz.build_scene(meshcat.Visualizer(window=rec), model, visual, scene["t"][:1],
                              scene["q"][:1], curve=scene["curve"][1][1])
    assert summary["frames"] == 1
    assert "set_animation" not in [umsgpack.unpackb(c)["type"] for c in rec.commands()]
    path = viz.export_html(tmp_path / "still.html", model, visual, scene["t"][:1],
                           scene["q"][:1], curve=scene["curve"][1][1])
    assert path.stat().st_size > 1e6


def test_scaled_meshes_keep_their_scale(panda, scene):
    """Keyframes carry position and quaternion only: a mesh scale gets its own track."""
    model, visual = panda
    scaled = visual.copy()
    scaled.geometryObjects[3].meshScale = np.array([2.0, 2.0, 2.0])
    rec = viz.SceneRecorder()
    viz.build_scene(meshcat.Visualizer(window=rec), model, scaled, scene["t"], scene["q"],
                    fps=np.int64(10))
    anim = umsgpack.unpackb(rec.commands()[-1])
    name = scaled.geometryObjects[3].name
    clip = next(a["clip"] for a in anim["animations"]
                if a["path"] == f"/meshcat/scene/robot/visuals/{name}")
    scale = next(tr for tr in clip["tracks"] if tr["name"] == ".scale")
    assert len(scale["keys"]) == 16 and scale["keys"][0]["value"] == [2.0, 2.0, 2.0]
    others = [a["clip"] for a in anim["animations"] if a["path"].endswith(
        scaled.geometryObjects[2].name)]
    assert all(tr["name"] != ".scale" for tr in others[0]["tracks"])


# -- the visual check ----------------------------------------------------------------------
def _chromium_or_skip():
    try:
        return viz.find_chromium()
    except viz.ChromiumNotFound as e:
        pytest.skip(f"headless Chromium not installed: {e}")


def test_screenshot_shows_robot_and_curve(panda, scene, tmp_path):
    _chromium_or_skip()
    model, visual = panda
    summary = viz.build_scene(meshcat.Visualizer(window=viz.SceneRecorder()), model, visual,
                              **scene)
    with_robot = viz.export_html(tmp_path / "robot.html", model, visual, **scene)
    without = viz.export_html(tmp_path / "bare.html", model, pin.GeometryModel(), **scene)
    t0 = time.perf_counter()
    a = load_png(viz.screenshot(with_robot, tmp_path / "robot.png", size=SIZE))
    t_shot = time.perf_counter() - t0
    b = load_png(viz.screenshot(without, tmp_path / "bare.png", size=SIZE))
    assert a.shape == b.shape == (SIZE[1], SIZE[0], 3)
    mb = with_robot.stat().st_size / 1e6
    print(f"\nscreenshot with the robot: {t_shot:.1f} s; HTML {mb:.1f} MB")

    # the robot: pixels its meshes change, inside where its joints project at the last frame
    data = model.createData()
    pin.forwardKinematics(model, data, scene["q"][-1])
    joints = np.array([data.oMi[j].translation for j in range(model.njoints)] +
                      [scene["ee"][-1, 4:]])
    jp = project(summary, joints)
    margin = BOX_MARGIN * (jp.max(0) - jp.min(0)) + BOX_MARGIN_PX
    x0, y0 = jp.min(0) - margin
    x1, y1 = jp.max(0) + margin
    diff = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 40
    yy, xx = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    in_box = (xx >= x0) & (xx <= x1) & (yy >= y0) & (yy <= y1)
    n_diff = int(diff.sum())
    share = float((diff & in_box).sum()) / max(n_diff, 1)
    print(f"robot: {n_diff} changed pixels, {share:.3f} inside its projected box")
    assert n_diff >= ROBOT_DIFF_MIN, f"robot barely drawn: {n_diff} changed pixels"
    assert share >= ROBOT_IN_BOX_MIN, f"robot pixels outside where it projects: {share:.3f}"

    # the curve: magenta around the current snapshot, none around the stale one
    cur = near_mask(project(summary, scene["curve"][1][1][:, 4:]), a.shape[:2], NEAR_PX)
    old = near_mask(project(summary, scene["curve"][1][0][:, 4:]), a.shape[:2], NEAR_PX) & ~cur
    for img, name in ((a, "with robot"), (b, "without robot")):
        m = magenta(img)
        n_cur, n_old = int((m & cur).sum()), int((m & old).sum())
        print(f"curve ({name}): {n_cur} magenta pixels at the current snapshot, {n_old} at the "
              f"stale one, {int(m.sum())} in all")
        assert n_cur >= CURVE_PIXELS_MIN, f"curve not drawn ({name}): {n_cur} magenta pixels"
        assert n_old <= STALE_CURVE_PIXELS_MAX, \
            f"stale curve snapshot still shown ({name}): {n_old} magenta pixels"
    # and no magenta anywhere else (the colour is the curve's alone)
    assert int((magenta(b) & ~cur).sum()) <= STALE_CURVE_PIXELS_MAX
    assert old.sum() > 2000, "the stale snapshot projects outside the image: the check is void"

    # held at t = 0.45 s: the earlier snapshot instead of the current one, and the push arrow
    # (0.3 … 0.6 s) pointing into the end effector
    t0 = time.perf_counter()
    e = load_png(viz.screenshot(without, tmp_path / "early.png", size=SIZE, at=EARLY_T))
    print(f"screenshot without the robot, held at {EARLY_T} s: {time.perf_counter() - t0:.1f} s")
    m = magenta(e)
    n_cur, n_old = int((m & cur & ~old).sum()), int((m & old).sum())
    k = int(np.argmin(np.abs(scene["t"] - EARLY_T)))
    tip = scene["ee"][k, 4:]
    force = scene["pushes"][0]["wrench"][:3]
    tail = tip - viz.ARROW_LENGTH * force / np.linalg.norm(force)
    arrow = near_mask(project(summary, np.stack([tail, tip])), e.shape[:2], NEAR_PX)
    n_arrow, n_arrow_end = int((red(e) & arrow).sum()), int((red(b) & arrow).sum())
    print(f"at {EARLY_T} s: {n_old} magenta pixels at the earlier snapshot, {n_cur} at the "
          f"later one; arrow: {n_arrow} red pixels ({n_arrow_end} there at the end)")
    assert n_old >= CURVE_PIXELS_MIN, f"earlier curve snapshot not shown at {EARLY_T} s: {n_old}"
    assert n_cur <= STALE_CURVE_PIXELS_MAX, f"later snapshot shown too early: {n_cur}"
    assert n_arrow >= ARROW_PIXELS_MIN, f"push arrow not drawn: {n_arrow} red pixels"
    assert n_arrow_end <= 0.2 * n_arrow, f"push arrow still shown after the push: {n_arrow_end}"


def test_screenshot_errors(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="no such HTML file"):
        viz.screenshot(tmp_path / "missing.html", tmp_path / "x.png")
    page = tmp_path / "p.html"
    page.write_text("<html></html>")
    monkeypatch.setenv("CDSM_CHROMIUM", str(tmp_path / "no-such-chromium"))
    with pytest.raises(viz.ChromiumNotFound, match="CDSM_CHROMIUM"):
        viz.screenshot(page, tmp_path / "x.png")
    monkeypatch.delenv("CDSM_CHROMIUM")
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(viz.ChromiumNotFound, match="install Debian's `chromium`"):
        viz.screenshot(page, tmp_path / "x.png")


FAKE_CHROMIUM = """#!{python}
# a browser that writes its screenshot, says so as Chromium does, and then {after}
import pathlib, sys, time
png = next(a.split("=", 1)[1] for a in sys.argv if a.startswith("--screenshot="))
data = {data!r}
pathlib.Path(png).write_bytes(data)
sys.stderr.write(f"{{len(data)}} bytes written to file {{png}}\\n")
sys.stderr.flush()
{tail}
"""


@pytest.mark.parametrize("after", ["hangs", "exits", "silent", "crashes"])
def test_screenshot_returns_when_written_even_if_the_browser_hangs(after, tmp_path, monkeypatch):
    """Headless Chromium may hang in its shutdown after writing the screenshot (the full-suite
    stall): the call returns once the file is reported written and has its size, and stops the
    browser. A browser that writes nothing still fails, naming the page."""
    data = (pathlib.Path(__file__).parent / "test_sim_viz.py").read_bytes()[:5000]
    tails = {"hangs": "time.sleep(600)", "exits": "sys.exit(0)",
             "silent": "time.sleep(600)", "crashes": "sys.exit(3)"}
    src = FAKE_CHROMIUM.format(python=sys.executable, after=after, data=data, tail=tails[after])
    if after in ("silent", "crashes"):     # never reports the file: the write is not trusted
        src = src.replace("sys.stderr.write(", "0 and sys.stderr.write(")
    fake = tmp_path / "fake-chromium"
    fake.write_text(src)
    fake.chmod(0o755)
    page = tmp_path / "p.html"
    page.write_text("<html></html>")
    monkeypatch.setenv("CDSM_CHROMIUM", str(fake))
    t0 = time.perf_counter()
    if after in ("hangs", "exits"):
        png = viz.screenshot(page, tmp_path / "x.png", timeout_s=60)
        assert png.read_bytes() == data
        assert time.perf_counter() - t0 < 30, "waited for a browser that had finished"
    else:
        with pytest.raises(RuntimeError, match="wrote no screenshot|did not finish") as e:
            viz.screenshot(page, tmp_path / "x.png", timeout_s=3)
        assert str(page) in str(e.value)
    # the browser's process group is gone either way
    left = [pid for pid in os.listdir("/proc") if pid.isdigit() and _alive(int(pid))
            and str(fake).encode() in _cmdline(pid)]
    assert not left, f"browser left running: pids {left}"


def _cmdline(pid: str) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


# -- the live viewer -----------------------------------------------------------------------
def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_live_viewer_serves_and_stops(panda, scene, capsys):
    import urllib.request

    model, visual = panda
    with viz.open_live(model, visual, **scene) as vis:
        proc = vis.window.server_proc
        url = vis.url()
        assert url in capsys.readouterr().out
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"meshcat" in r.read().lower()
        # meshcat's own static_html from the server: the animation after every object
        page = vis.static_html()
        blobs = re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", page)
        import base64

        types = [umsgpack.unpackb(base64.b64decode(x))["type"] for x in blobs]
        assert types.count("set_animation") == 1 and types[-1] == "set_animation"
        assert types.count("set_object") > visual.ngeoms
        # what a browser that connects now receives: every object, then the animation
        received = _websocket_commands(url)
        assert received[-1]["type"] == "set_animation"
        got = {c["path"] for c in received if c["type"] == "set_object"}
        for g in visual.geometryObjects:
            assert f"/meshcat/scene/robot/visuals/{g.name}" in got
    assert proc.poll() is not None, "meshcat server still running after close()"


def _websocket_commands(web_url, timeout=30.0):
    """The commands a browser receives on connecting to the server, up to set_animation."""
    import asyncio

    import tornado.websocket

    ws_url = re.sub(r"^http://([^/]+)/.*$", r"ws://\1/", web_url)

    async def grab():
        ws = await tornado.websocket.websocket_connect(ws_url)
        out = []
        try:
            while not out or out[-1]["type"] != "set_animation":
                msg = await asyncio.wait_for(ws.read_message(), timeout)
                assert msg is not None, "the server closed the websocket"
                out.append(umsgpack.unpackb(msg))
        finally:
            ws.close()
        return out

    return asyncio.run(grab())


def test_live_server_dies_with_a_killed_parent(tmp_path):
    """A parent ended by SIGTERM (no atexit) or SIGKILL leaves no meshcat server behind."""
    script = textwrap.dedent("""
        import sys, time
        import numpy as np
        from cdsm_casadi.sim import viz
        import example_robot_data as erd, pinocchio as pin
        r = erd.load("panda")
        m, (v, _) = pin.buildReducedModel(r.model, [r.visual_model, r.collision_model],
                                          [8, 9], r.q0)
        vis = viz.open_live(m, pin.GeometryModel(), [0.0, 1.0], np.tile(r.q0[:7], (2, 1)))
        print("server", vis.window.server_proc.pid, flush=True)
        time.sleep(60)
    """)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, cwd=os.getcwd())
        try:
            line = ""
            deadline = time.monotonic() + 60
            while not line.startswith("server") and time.monotonic() < deadline:
                raw = parent.stdout.readline()
                if not raw:
                    break
                line = raw.decode().strip()
            assert line.startswith("server"), parent.stderr.read().decode()[-2000:]
            server = int(line.split()[1])
            assert _alive(server)
            parent.send_signal(sig)
            parent.wait(timeout=10)
            deadline = time.monotonic() + 5
            while _alive(server) and time.monotonic() < deadline:
                time.sleep(0.05)
            alive = _alive(server)
            if alive:
                os.kill(server, signal.SIGKILL)
            assert not alive, f"meshcat server {server} outlived its parent ({sig.name})"
        finally:
            if parent.poll() is None:
                parent.kill()
                parent.wait()
            for s in (parent.stdout, parent.stderr):
                s.close()
