"""``report.html`` of a skill folder: one self-contained page that opens offline.

Sections: the fit's figures (time, iterations, residual) and the data's provenance; for SO(3) and
SE(3) a meshcat scene (viewer and scene inline) animating frames along the curve and along
rollouts from perturbed starts; the demos and the fitted curve (ℝ²: with the vector field;
S²: on the sphere; SE(3): position paths with orientation triads; SO(3): triads along the
phase; SPD(2): ellipses); the curve's components over the phase; per-demo residuals; the
rollouts' distance to the goal; speed and phase profiles of rollouts and demos.

Figures are matplotlib PNGs inlined as base64 (Figure objects, never pyplot). The meshcat
viewer (``meshcat``, the ``sim`` extra) is imported only when a scene is drawn; without it the
page says so and shows the figures. Opened as ``report.html#t=end`` (or ``#t=1.5``) the scene's
animation is held at that time (for screenshots).

Layer 7 (front ends).
"""
from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from ..core._io import atomic_write_text
from ..geometry.manifolds import SO3
from .plotting import (BASE_COLOR, CURVE_COLOR, DEMO_COLOR, END_COLOR, plot_components,
                       plot_s2_fit, plot_spd2_ellipses)

ROLLOUT_COLOR = "#e6550d"
#: the scene's curve colour (magenta; the pixel check looks for it) and the rollouts' (orange)
SCENE_CURVE = 0xd01c8b
SCENE_ROLLOUT = 0xf16913
SCENE_DEMO = 0x9ecae1
SCENE_HEIGHT_PX = 520
SCENE_FPS = 30
SCENE_FRAMES = 120


# -- figures --------------------------------------------------------------------------------
def _new_figure(figsize):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    from matplotlib.figure import Figure    # as in cdsm_casadi.frontends.plotting: `cdsm` starts without matplotlib
    return Figure(figsize=figsize, layout="constrained")


def _png(fig, dpi: int = 100) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _rot(q):
    return SO3().to_matrix(np.asarray(q, dtype=float))


def _triads(ax, pos, R, size):
    for k, c in enumerate(("#d62728", "#2ca02c", "#1f77b4")):
        d = R[:, :, k] * size
        for p, v in zip(pos, d):
            ax.plot([p[0], p[0] + v[0]], [p[1], p[1] + v[1]], [p[2], p[2] + v[2]], color=c, lw=1.4)


def _equal_3d(ax, pts):
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c, r = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-9)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)


def fig_fit(manifold: str, curve, ds, demos, rollouts):
    """The demos (light blue), the curve (dark blue), rollouts from perturbed starts (orange)."""
    s = np.linspace(0, 1, 300)
    G = curve(s)
    if manifold == "S2":
        fig = _new_figure((6.5, 6.5))
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
        for X in rollouts:
            ax.plot(*(1.004 * X).T, color=ROLLOUT_COLOR, lw=1.2, zorder=3)
        return plot_s2_fit(curve, demos, ax=ax, title="demos and fitted curve on S², rollouts (orange)")
    if manifold == "SPD2":
        return plot_spd2_ellipses(curve, demos, title="SPD(2): demos and curve as ellipses")
    if manifold.startswith("SPD"):                              # SPD3 … SPD6
        return plot_components(curve, demos, title=f"{curve.manifold.name} entries: demos and curve")
    if manifold not in ("R2", "R3", "S2", "SO3", "SE3"):         # R<n>: a joint space
        return plot_components(curve, demos, title=f"{curve.manifold.name}: each coordinate (joint) over the "
                                                   "phase, demos (light) and curve (dark)")
    if manifold == "R2":
        fig = _new_figure((7.5, 6))
        ax = fig.add_subplot()
        pts = np.concatenate(demos + [G] + list(rollouts))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.15 * (hi - lo).max()
        xs, ys = np.linspace(lo[0] - pad, hi[0] + pad, 30), np.linspace(lo[1] - pad, hi[1] + pad, 30)
        XX, YY = np.meshgrid(xs, ys)
        F = ds.evaluate(np.stack([XX.ravel(), YY.ravel()], axis=1))["f"]
        ax.streamplot(xs, ys, F[:, 0].reshape(XX.shape), F[:, 1].reshape(XX.shape), color="#bbbbbb",
                      density=1.1, linewidth=0.7)
        for d in demos:
            ax.plot(*d.T, color=DEMO_COLOR, lw=2)
        for X in rollouts:
            ax.plot(*X.T, color=ROLLOUT_COLOR, lw=1.3)
            ax.plot(*X[0], "o", color=ROLLOUT_COLOR, ms=4)
        ax.plot(*G.T, color=CURVE_COLOR, lw=2.2)
        ax.plot(*curve.end_point, "*", color=END_COLOR, ms=14)
        ax.set_aspect("equal")
        ax.set_title("vector field, demos (light blue), curve (dark blue), rollouts (orange)")
        return fig
    fig = _new_figure((7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    if manifold == "R3":
        paths = ([(d, DEMO_COLOR, 2) for d in demos] + [(X, ROLLOUT_COLOR, 1.2) for X in rollouts]
                 + [(G, CURVE_COLOR, 2.2)])
        for P, c, lw in paths:
            ax.plot(*P.T, color=c, lw=lw)
        _equal_3d(ax, np.concatenate([p for p, _, _ in paths]))
        ax.set_title("demos (light blue), curve (dark blue), rollouts (orange)")
        return fig
    if manifold == "SE3":
        for d in demos:
            ax.plot(*d[:, 4:].T, color=DEMO_COLOR, lw=2)
        for X in rollouts:
            ax.plot(*X[:, 4:].T, color=ROLLOUT_COLOR, lw=1.2)
        ax.plot(*G[:, 4:].T, color=CURVE_COLOR, lw=2.2)
        pts = np.concatenate([d[:, 4:] for d in demos] + [G[:, 4:]] + [X[:, 4:] for X in rollouts])
        size = 0.08 * float(np.max(pts.max(0) - pts.min(0)))
        k = np.linspace(0, 1, 9)
        _triads(ax, curve(k)[:, 4:], _rot(curve(k)[:, :4]), size)
        _equal_3d(ax, pts)
        ax.set_title("positions: demos (light blue), curve (dark blue) with frames, rollouts (orange)")
        return fig
    # SO3: frames along the phase (a film strip on the x axis)
    k = np.linspace(0, 1, 11)
    pos = np.stack([k * 10, np.zeros_like(k), np.zeros_like(k)], axis=1)
    _triads(ax, pos, _rot(curve(k)[:, :4]), 0.9)
    for d in demos:     # the demos' frames at the same phases, lighter
        idx = np.minimum((k * (d.shape[0] - 1)).round().astype(int), d.shape[0] - 1)
        R = _rot(d[idx])
        for p, Rk in zip(pos, R):
            ax.plot(*np.stack([p, p + 0.9 * Rk[:, 0]]).T, color=DEMO_COLOR, lw=0.8)
    ax.set_xlim(-1, 11)
    ax.set_ylim(-1.5, 1.5)
    ax.set_zlim(-1.5, 1.5)
    ax.set_box_aspect((12, 3, 3))
    ax.set_title("SO(3): the curve's frames at phases 0, 0.1, …, 1 (x red, y green, z blue); "
                 "demos' x axes light blue", fontsize=9)
    return fig


def fig_residuals(residuals):
    fig = _new_figure((7.5, 2.8))
    ax = fig.add_subplot()
    names = [r["demo"] for r in residuals]
    x = np.arange(len(names))
    ax.bar(x - 0.2, [r["mean"] for r in residuals], 0.4, color=CURVE_COLOR, label="mean")
    ax.bar(x + 0.2, [r["max"] for r in residuals], 0.4, color=BASE_COLOR, label="max")
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.set_ylabel("distance to the curve")
    ax.legend(fontsize=8)
    ax.set_title("per-demo residuals (geodesic distance of each sample to its closest curve point)", fontsize=9)
    return fig


def profiles(manifold, ds, rollouts, dt: float, demos, times):
    """Phase s̃(x(t)), speed ‖f(x(t))‖ and distance to the goal along the rollouts; the demos'
    speed from their samples."""
    M = ds.manifold
    B, n1 = rollouts.shape[:2]
    flat = rollouts.reshape((B * n1,) + tuple(M.point_shape))
    ev = ds.evaluate(flat)
    f = ev["Df"] if "Df" in ev else ev["f"]         # a VariableDampingDS: the damped velocity
    speed = np.atleast_1d(M.norm(flat, f)).reshape(B, n1)
    phase = np.asarray(ev["s"])
    if phase.ndim == 2:         # a MultiCurveDS: each slot's phase, weighted
        phase = np.sum(ev["weights"] * phase, axis=1)
    phase = phase.reshape(B, n1)
    goal = ds.curve.end_point if hasattr(ds, "curve") else ds.goal
    duration = getattr(ds, "duration", None) or getattr(ds, "ds_options", {}).get("duration", 1.0)
    dist = np.atleast_1d(M.dist(flat, np.broadcast_to(goal, flat.shape))).reshape(B, n1)
    demo_speed = []
    for k, d in enumerate(demos):
        t = times[k] if times[k] is not None else np.linspace(0, duration, d.shape[0])
        h = max(1, d.shape[0] // 20)     # differences over h samples: sensor noise not amplified 1/dt
        step = np.atleast_1d(M.dist(d[:-h], d[h:]))
        demo_speed.append((0.5 * (t[:-h] + t[h:]), step / (t[h:] - t[:-h])))
    return {"t": np.arange(n1) * dt, "speed": speed, "phase": phase, "dist": dist, "demo_speed": demo_speed}


#: the groups' colours (matplotlib's tab10)
GROUP_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                "#bcbd22", "#17becf")


def fig_groups(manifold: str, curves, groups, demos):
    """The curves of a skill of several curves and their demos, coloured by group (curve k: the
    demos of ``groups[k]``): positions in the plane of the first two coordinates (ℝⁿ, S²: x, y;
    SE(3): the translation's x, y), else the first coordinate over the phase."""
    s = np.linspace(0, 1, 300)
    fig = _new_figure((7.5, 5.5))
    ax = fig.add_subplot()
    planar = manifold.startswith("R") or manifold in ("S2", "SE3")

    def xy(P):
        P = np.asarray(P).reshape(len(P), -1)
        return P[:, 4:6] if manifold == "SE3" else P[:, :2]
    for k, (c, g) in enumerate(zip(curves, groups)):
        col = GROUP_COLORS[k % len(GROUP_COLORS)]
        for i in g:
            d = demos[i]
            if planar and xy(d).shape[1] == 2:
                ax.plot(*xy(d).T, color=col, lw=1, alpha=0.35)
            else:
                ax.plot(np.linspace(0, 1, d.shape[0]), np.asarray(d).reshape(len(d), -1)[:, 0], color=col, lw=1,
                        alpha=0.35)
        G = c(s)
        lab = f"curve {k}: demos {', '.join(str(i) for i in g)}"
        if planar and xy(G).shape[1] == 2:
            ax.plot(*xy(G).T, color=col, lw=2.2, label=lab)
        else:
            ax.plot(s, np.asarray(G).reshape(len(G), -1)[:, 0], color=col, lw=2.2, label=lab)
    if planar:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    else:
        ax.set_xlabel("phase")
    ax.legend(fontsize=8)
    ax.set_title("the curves and their demos (light), coloured by group", fontsize=10)
    return fig


def fig_profiles(prof):
    fig = _new_figure((10, 3.2))
    axs = fig.subplots(1, 3)
    t = prof["t"]
    for b in range(prof["speed"].shape[0]):
        axs[0].semilogy(t, np.maximum(prof["dist"][b], 1e-12), color=ROLLOUT_COLOR, lw=1)
        axs[1].plot(t, prof["phase"][b], color=ROLLOUT_COLOR, lw=1)
        axs[2].plot(t, prof["speed"][b], color=ROLLOUT_COLOR, lw=1)
    for td, v in prof["demo_speed"]:
        axs[2].plot(td, v, color=DEMO_COLOR, lw=1)
    axs[0].set_title("distance to the goal", fontsize=9)
    axs[1].set_title("phase s̃(x(t))", fontsize=9)
    axs[2].set_title("speed ‖f(x)‖ (demos: light blue)", fontsize=9)
    for ax in axs:
        ax.set_xlabel("t [s]")
    return fig


# -- the meshcat scene ----------------------------------------------------------------------------
def _meshcat():
    """meshcat's modules, imported here only: meshcat is optional (the ``sim`` extra), and a report
    without it has no 3-D scene (ImportError, which :func:`render` turns into a note)."""
    # optional: the sim extra (meshcat)
    import meshcat
    import meshcat.animation
    import meshcat.commands
    import meshcat.geometry
    import meshcat.path
    import meshcat.transformations
    import umsgpack     # meshcat's own dependency
    return meshcat, umsgpack

class _Recorder:
    """A meshcat window that keeps the packed commands in the order sent (no server)."""

    def __init__(self):
        self.commands: list[bytes] = []

    def send(self, command):
        self.commands.append(_meshcat()[1].packb(command.lower()))


def _frame_matrix(pose, manifold: str, offset=None) -> np.ndarray:
    T = np.eye(4)
    if manifold == "SE3":
        T[:3, :3] = _rot(pose[:4])
        T[:3, 3] = pose[4:]
    else:
        T[:3, :3] = _rot(pose)
        if offset is not None:
            T[:3, 3] = offset
    return T


def _points_object(pts, color: int, size: float):
    mg = _meshcat()[0].geometry
    c = np.array([(color >> 16) & 255, (color >> 8) & 255, color & 255], float) / 255.0
    cols = np.repeat(c[:, None], pts.shape[0], axis=1)
    return mg.Points(mg.PointsGeometry(np.asarray(pts, float).T, color=cols), mg.PointsMaterial(size=size))


def _draw_triad(vis, length: float):
    meshcat = _meshcat()[0]
    mg, tf = meshcat.geometry, meshcat.transformations
    w = 0.12 * length
    for k, color in enumerate((0xd62728, 0x2ca02c, 0x1f77b4)):
        lengths = [w, w, w]
        lengths[k] = length
        off = np.zeros(3)
        off[k] = length / 2
        node = vis["xyz"[k]]
        node.set_object(mg.Box(lengths), mg.MeshLambertMaterial(color=color))
        node.set_transform(tf.translation_matrix(off))


def scene_commands(manifold: str, curve, rollouts, demos=()) -> list[bytes]:
    """The packed meshcat commands of the skill's scene (SO3/SE3): the curve (magenta points),
    demos (light blue), rollouts (orange) and frames animated along the curve and the rollouts."""
    meshcat = _meshcat()[0]
    mg, tf = meshcat.geometry, meshcat.transformations
    Animation, SetProperty, MPath = meshcat.animation.Animation, meshcat.commands.SetProperty, meshcat.path.Path
    rec = _Recorder()
    vis = meshcat.Visualizer(window=rec)
    root = vis["skill"]
    s = np.linspace(0, 1, 600)
    G = curve(s)
    R = np.asarray(rollouts)
    if manifold == "SE3":
        pos = lambda X: X[:, 4:]                      # noqa: E731
        offsets = [None] * (1 + len(R))
        allp = np.concatenate([pos(G)] + [pos(X) for X in R] + [pos(d) for d in demos])
        center = (allp.max(0) + allp.min(0)) / 2
        extent = max(float(np.max(allp.max(0) - allp.min(0))), 1e-9)
    else:   # SO3: each frame at its own place, the trace of its x axis's tip
        offsets = [np.zeros(3)] + [np.array([0.0, 2.6 * (k + 1), 0.0]) for k in range(len(R))]
        pos = None
        center = np.array([0.0, 1.3 * len(R), 0.0])
        extent = 2.6 * (len(R) + 1)
    scale = 2.4 / extent
    T = np.diag([scale, scale, scale, 1.0])
    T[:3, 3] = -scale * center
    root.set_transform(T)
    unit = extent        # lengths below in data units (point sizes: in the viewer's units, unscaled)
    if manifold == "SE3":
        root["curve"].set_object(_points_object(pos(G), SCENE_CURVE, 0.07))
        for k, d in enumerate(demos):
            root[f"demos/{k}"].set_object(_points_object(pos(d), SCENE_DEMO, 0.03))
        for k, X in enumerate(R):
            root[f"rollouts/{k}"].set_object(_points_object(pos(X), SCENE_ROLLOUT, 0.045))
        goal = G[-1, 4:]
        triad_len = 0.12 * unit
    else:
        tip = lambda X, o: (_rot(X)[:, :, 0] + o)     # noqa: E731
        root["curve"].set_object(_points_object(tip(G, offsets[0]), SCENE_CURVE, 0.07))
        for k, X in enumerate(R):
            root[f"rollouts/{k}"].set_object(_points_object(tip(X, offsets[k + 1]), SCENE_ROLLOUT, 0.045))
        goal = _rot(G[-1])[:, 0]
        triad_len = 0.9
    root["goal"].set_object(mg.Sphere(0.02 * unit if manifold == "SE3" else 0.08),
                            mg.MeshLambertMaterial(color=0x31a354))
    root["goal"].set_transform(tf.translation_matrix(goal if manifold == "SE3" else goal + offsets[0]))
    paths = [G[np.linspace(0, len(G) - 1, SCENE_FRAMES).round().astype(int)]] + \
        [X[np.linspace(0, len(X) - 1, SCENE_FRAMES).round().astype(int)] for X in R]
    anim = Animation(default_framerate=SCENE_FPS)
    for k, P in enumerate(paths):
        node = root[f"frames/{k}"]
        _draw_triad(node, triad_len * (1.3 if k == 0 else 1.0))
        node.set_transform(_frame_matrix(P[0], manifold, offsets[k]))
        for i, x in enumerate(P):
            anim.at_frame(node, i).set_transform(_frame_matrix(x, manifold, offsets[k]))
    rec.send(SetProperty("visible", False, MPath(("Grid",))))
    rec.send(SetProperty("position", [1.5, 1.1, 1.8], MPath(("Cameras", "default", "rotated", "<object>"))))
    vis.set_animation(anim, play=True, repetitions=1)
    return rec.commands


def send_commands(vis, commands: list[bytes]) -> None:
    """Send packed scene commands (:func:`scene_commands`) to a live ``meshcat.Visualizer``."""
    umsgpack = _meshcat()[1]

    class _Raw:
        def __init__(self, data):
            self.data = data

        def lower(self):
            return self.data

    for c in commands:
        vis.window.send(_Raw(umsgpack.unpackb(c)))


def scene_page(commands: list[bytes], hold: str = "") -> str:
    """A whole page: meshcat's viewer (inline) and the commands, applied before the first frame.
    ``hold``: ``""`` (play), ``"end"`` or a time in seconds to hold the animation at."""
    meshcat = _meshcat()[0]
    js = (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text()
    blobs = ",\n".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in commands)
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>cdsm skill scene</title>
<style>body {{ margin: 0; }} #meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}</style>
</head><body><div id="meshcat-pane"></div>
<script>
{js}
</script>
<script>
(function () {{
  var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
  var commands = [
{blobs}
  ];
  for (var i = 0; i < commands.length; i++) {{
    var s = atob(commands[i]);
    var b = new Uint8Array(s.length);
    for (var j = 0; j < s.length; j++) b[j] = s.charCodeAt(j);
    viewer.handle_command_bytearray(b);
  }}
  var hold = "{hold}";
  var a = viewer.animator;
  if (hold && a && a.actions.length) {{
    a.pause();
    a.seek(hold === "end" ? a.duration : parseFloat(hold));
  }}
}})();
</script></body></html>
"""


def scene_iframe(commands: list[bytes]) -> str:
    """The scene in an iframe of the report (its own page, so the viewer sizes to the frame);
    the report's URL fragment ``#t=end`` / ``#t=<seconds>`` holds the animation there."""
    page = json.dumps(scene_page(commands, "__CDSM_HOLD__")).replace("</", "<\\/")
    style = f"width: 100%; height: {SCENE_HEIGHT_PX}px; border: 1px solid #ccc;"
    return f"""<iframe id="scene" title="meshcat scene" style="{style}"></iframe>
<script>
(function () {{
  var page = {page};
  var m = /(?:^#|&)t=([0-9.]+|end)(?:&|$)/.exec(location.hash);
  document.getElementById("scene").srcdoc = page.replace("__CDSM_HOLD__", m ? m[1] : "");
}})();
</script>"""


# -- the page -------------------------------------------------------------------------------------
def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return html.escape(str(v))


def _table(rows, head=None) -> str:
    h = "" if head is None else "<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{h}{body}</table>"


def _img(fig, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{_png(fig)}">'


def render(info: dict, curve, ds, recordings, rollouts, curves=None) -> str:
    """The report page as a string (see the module docstring)."""
    manifold = info["manifold"]
    demos = recordings.demos
    times = [r.times for r in recordings.recordings]
    rollouts = np.asarray(rollouts)
    fit = info["fit"]
    g = info["gains"]
    summary = _table([
        ("manifold", info["manifold_name"]), ("segments", info["segments"]),
        ("gains k_tc, k_nc, k_g", f"{g['k_tc']:g}, {g['k_nc']:g}, {g['k_g']:g}"),
        ("duration (s)", g["duration"]), ("length scale L_c", info.get("length_scale")),
        ("quaternion order in the files", info.get("quaternion")),
        ("columns", ", ".join(([info["columns"]["time"]] if info["columns"].get("time") else [])
                              + info["columns"]["names"])),
        ("IPOPT status", fit["status"]), ("iterations", fit["iterations"]),
        ("fit time total (s)", fit["time_total"]), ("  NLP build / load (s)", fit["time_build"]),
        ("  solve (s)", fit["time_solve"]), ("mean residual", fit["residual_mean"]),
        ("rms residual", fit["residual_rms"]), ("samples fitted", fit["n_samples"]),
        ("evaluator", "none" if info.get("evaluator") is None else
         f"{info['evaluator']['name']}.h / .c, {info['evaluator']['library']} ({info['evaluator']['build']})"),
    ])
    kind = info.get("kind")
    if kind is not None:       # skill_kinds: several curves, a speed limit, damping
        tm, dm = info.get("timing"), info.get("damping")
        summary += _table([
            ("curves", f"{kind['curves']} ({kind['n_curves']} curve(s); asked: --curves {kind['requested']})"),
            ("how", kind["rule"]),
            ("speed limit v_max", "none" if tm is None else f"{tm['v_max']:g} (duration {tm['duration']:.4g} s)"),
            ("variable damping", "no" if dm is None else
             f"d = {dm['d']:.3g}, threshold {dm['threshold']:.3g}, smallest gain {dm['gain_min']:.3g}")])
    data = _table([(d["demo"], d["sha256"][:16] + "…", d["rows_used"], d["rows_dropped"], d["sign_flips"],
                    d["renormalized"], d["duration"]) for d in info["data"]],
                  ["demo", "sha256", "rows used", "rows dropped", "sign flips fixed", "re-normalised", "duration (s)"])
    res = _table([(r["demo"], r["samples"], r["mean"], r["max"], r["end_to_goal"]) for r in info["residuals"]],
                 ["demo", "samples", "mean distance to curve", "max", "end → goal"])
    ro = info["rollouts"]
    roll = _table([(k, d) for k, d in enumerate(ro["final_distance_to_goal"])],
                  ["rollout", f"distance to the goal after {ro['steps']} steps of {ro['dt']:.3g} s"])
    scene = ""
    if manifold in ("SO3", "SE3"):
        try:
            scene = ("<h2>Frames along the curve and along rollouts (meshcat)</h2>"
                     "<p>Large triad: the curve; small triads: rollouts from perturbed starts (orange "
                     "traces); magenta: the curve; light blue: demos; green: the goal. Drag to orbit; "
                     "Animations › play to replay.</p>"
                     + scene_iframe(scene_commands(manifold, curve, rollouts, demos if manifold == "SE3" else ())))
        except ImportError as exc:
            scene = (f"<p class=note>No 3-D scene: meshcat is not installed ({html.escape(str(exc))}); "
                     f"pip install meshcat (the <code>sim</code> extra).</p>")
    prof = profiles(manifold, ds, rollouts, ro["dt"], demos, times)
    figs = [("Demos and fitted curve", fig_fit(manifold, curve, ds, demos, rollouts)),
            ("Components over the phase", plot_components(curve, demos, phases=recordings.phases)),
            ("Per-demo residuals", fig_residuals(info["residuals"])),
            ("Rollouts from perturbed starts: distance, phase and speed", fig_profiles(prof))]
    groups_table = ""
    if curves is not None:      # several curves: by group, first
        cs, groups = curves
        figs.insert(0, ("Curves by group", fig_groups(manifold, cs, groups, demos)))
        figs[1] = ("Demos, curve 0 and the field's rollouts", fig_fit(manifold, cs[0], ds, demos, rollouts))
        figs[2] = ("Curve 0's components over the phase", plot_components(cs[0], [demos[i] for i in groups[0]]))
        groups_table = _table([(k, ", ".join(recordings.recordings[i].label for i in g), c.n_segments,
                                c.info.get("residual_mean")) for k, (c, g) in enumerate(zip(cs, groups))],
                              ["curve", "demos (its group)", "segments", "mean residual"])
    body = []
    for title, fig in figs:
        body.append(f"<h2>{html.escape(title)}</h2>{_img(fig, title)}")
        if title.startswith("Curves by group"):
            body.append(groups_table)
        if title.startswith("Per-demo"):
            body.append(res)
        if title.startswith("Rollouts"):
            body.append(roll)
    name = html.escape(info["name"])
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>cdsm skill {name}: {html.escape(info['manifold_name'])}</title>
<style>
body {{ font: 14px/1.4 sans-serif; margin: 16px 24px; color: #222; max-width: 1100px; }}
table {{ border-collapse: collapse; margin: 6px 0 14px; }}
td, th {{ border: 1px solid #ccc; padding: 2px 8px; text-align: left; font-size: 13px; }}
th {{ background: #f2f2f2; }}
img {{ max-width: 100%; }}
h1 {{ font-size: 20px; margin: 0 0 6px; }} h2 {{ font-size: 16px; margin: 18px 0 6px; }}
.note {{ color: #a33; }}
.cols {{ display: flex; gap: 24px; flex-wrap: wrap; }}
</style></head><body>
<h1>Skill <code>{name}</code> on {html.escape(info['manifold_name'])}: {len(demos)} demos,
fitted {html.escape(info['created'])}</h1>
<div class="cols"><div>{summary}</div><div><b>Data</b>{data}</div></div>
{scene}
{''.join(body)}
<p style="color:#777">cdsm-casadi {html.escape(info['cdsm_casadi'])}. Fit time: IPOPT solve plus, on the
first fit of a problem size, building and compiling the NLP (cached on disk afterwards).</p>
</body></html>
"""


def write_report(path, info: dict, curve, ds, recordings, rollouts, curves=None) -> Path:
    """Write :func:`render`'s page to ``path`` atomically; returns the path. ``curves``: (the
    curves, the groups of demo indices) of a skill of several curves (``ds`` its MultiCurveDS):
    a figure and a table of the curves coloured by group."""
    return atomic_write_text(path, render(info, curve, ds, recordings, rollouts, curves))


__all__ = ["render", "write_report", "scene_commands", "send_commands", "scene_page", "scene_iframe", "profiles"]
