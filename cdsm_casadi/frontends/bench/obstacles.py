"""obstacle modulation on S², SO(3), SE(3): penetrations, success, path, time, query cost in C

Random scenes (issue 24, item 5) for a curve DS on each manifold (a hand-made curve, so no fit
runs), with 1, 3 and 10 moving obstacles (:mod:`cdsm_casadi.extensions.obstacles`):

* S²: geodesic discs (radius 0.08–0.2 rad) turning about random axes at up to 0.3 rad/s;
* SO(3): tool-axis cones (keep out of 0.1–0.25 rad around random axes; in half the scenes the
  first obstacle instead keeps the tool axis within 60–80° of the world vertical);
* SE(3): balls, capsules, boxes and ellipsoids (5–10 cm) moving at up to 0.1 m/s, avoided by the
  gripper position, the rotation of the twist untouched.

The obstacles move for ``--move`` seconds (default 2 s) and then stop, so the goal is reachable in
every scene: scenes are drawn (batch rejection sampling, :func:`random_scenes`: seconds for 1000)
so that the start is outside every obstacle, no obstacle ever covers the goal, and obstacles stay
apart from one another (the modulation's assumption) over the whole motion. Each scene is rolled out with dt = 0.01 (``--steps`` steps)
and compared with the DS's rollout without obstacles from the same start:

* penetrations: scenes in which some state has h < 0 for some obstacle (must be 0);
* success: final distance to the goal < ``--tol`` (and no penetration);
* stalls: failed scenes whose final speed is < 1e-3 within an obstacle's influence (a saddle, or
  a start pinned by an obstacle); the rest are "slow";
* extra path length (median of L_obs / L_free − 1) and time to the goal (median, successes);
* query time in C: the DS graph alone and with the modulation of 10 active obstacles, both
  mapped over 1000 points in one compiled function (µs per point; target ≤ 2×).

One table, JSON (``bench_obstacles.json`` in ``--out``, a ``penetrations`` count per scene set)
and PNGs of the fields with the obstacles (S²: on the sphere; SE(3): rollouts seen from above).
"""
from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np

from ...core._build import compile_cached
from ...core._io import atomic_write_text
from ...core.messages import show
from ...curves.curve import BezierCurve
from ...extensions.ds import CurveDS
from ...extensions.obstacles import (C_FLAGS, FAR, Box, Capsule, Ellipsoid, GeodesicDisc, ObstacleDS, ToolAxisCone,
                                     modulation_function)
from ...geometry.manifolds import SE3, SO3, Sphere
from ..plotting import plot_sphere, save_figure

MANIFOLDS = ("S2", "SO3", "SE3")
COUNTS = (1, 3, 10)
DT = 0.01
#: share of the obstacles placed on the start's free path (the rest anywhere near the goal)
ON_PATH = 0.7
GAINS = dict(k_tc=1.0, k_nc=3.0, k_g=8.0)
#: the graphs' slots for the random scenes (SE(3): any mix of the four shapes up to 10)
CAPACITY = {"S2": {"disc": 10}, "SO3": {"cone": 10},
            "SE3": {"ellipsoid": 10, "box": 10, "capsules": (10, 1)}}
#: the slots for the query cost: 10 obstacles of the cheapest kind... of each manifold's kind
QUERY_CAPACITY = {"S2": {"disc": 10}, "SO3": {"cone": 10},
                  "SE3": {"ellipsoid": 10, "box": 0, "capsules": (0, 0)}}


def add_arguments(p):
    p.add_argument("--scenes", type=int, default=1000, help="random scenes per manifold and count (default 1000)")
    p.add_argument("--steps", type=int, default=500, help="rollout steps of dt = 0.01 (default 500)")
    p.add_argument("--move", type=float, default=2.0, help="seconds the obstacles move before stopping")
    p.add_argument("--tol", type=float, default=0.02, help="success: final distance to the goal (manifold metric)")
    p.add_argument("--manifolds", default=",".join(MANIFOLDS), help="subset of S2,SO3,SE3")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--out", default="results/bench_obstacles", help="output directory")


# -- the DSs (hand-made curves) -----------------------------------------------------------------
def curve_ds(name: str) -> CurveDS:
    """A one-segment curve DS per manifold, ending at the manifold's goal (:func:`goal`)."""
    if name == "S2":
        M = Sphere()
        p0 = np.array([np.sin(1.4), 0.0, np.cos(1.4)])
        w3 = M.log(p0, goal(name))
        w2 = 0.5 * w3 + np.array([0.0, 0.35, 0.0])
    elif name == "SO3":
        M = SO3()
        p0 = M.exp(M.identity(), np.array([1.2, 0.3, 0.0]))
        w3 = M.log(p0, goal(name))
        w2 = 0.5 * w3 + np.array([0.0, 0.0, 0.3])
    else:
        M = SE3(length_scale=0.1)
        p0 = np.concatenate([SO3().exp(SO3().identity(), np.array([0.0, 0.0, -0.8])), [-0.3, 0.0, 0.0]])
        w3 = M.log(p0, goal(name))
        w2 = 0.5 * w3 + np.array([0.0, 0.0, 0.0, 0.0, 0.1, 0.0])
    return CurveDS(BezierCurve(M, p0[None], w2[None], w3[None]), **GAINS)


def goal(name: str) -> np.ndarray:
    return {"S2": np.array([0.0, 0.0, 1.0]), "SO3": np.array([1.0, 0, 0, 0]),
            "SE3": np.array([1.0, 0, 0, 0, 0.3, 0.0, 0.0])}[name]


def _centre(o):
    return o.centre if hasattr(o, "centre") else 0.5 * (o.starts[0] + o.ends[0])


def random_starts(name, rng, n):
    """Starts around the curve's start: S², SO(3): within 0.5 rad; SE(3): 15 cm and 0.3 rad."""
    ds = curve_ds(name)
    M, p0 = ds.manifold, ds.curve.start_point
    if name == "S2":
        v = rng.normal(size=(n, 3)) * 0.25
        v -= (v @ p0)[:, None] * p0
    elif name == "SO3":
        v = rng.normal(size=(n, 3)) * 0.25
    else:
        v = np.concatenate([rng.normal(size=(n, 3)) * 0.15, rng.normal(size=(n, 3)) * 0.07], axis=1)
    return M.exp(np.broadcast_to(p0, (n,) + p0.shape), v)


# -- random scenes (batch rejection sampling) ------------------------------------------------------
#: the times at which the obstacles' separation is checked, over the motion (9 samples of ``move``)
N_TIMES = 9
#: candidates drawn per pending scene and round, rounds per obstacle before a scene starts over
CANDIDATES, ROUNDS = 8, 25


def _sample_times(move):
    return np.linspace(0.0, move, N_TIMES)


def _units(rng, shape):
    v = rng.normal(size=tuple(shape) + (3,))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angles(a, b):
    """∠(a, b) along the last axis (broadcast)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _turned(c, w, times):
    """c (P, 3) turned by the rotations exp(t ω) (ω (P, 3)) at each time: (P, T, 3) (Rodrigues)."""
    th = np.linalg.norm(w, axis=-1)[:, None] * times[None]                 # (P, T)
    k = w / np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-300)
    kc = np.cross(k, c)[:, None]
    kd = np.sum(k * c, axis=-1)[:, None, None]
    return (c[:, None] * np.cos(th)[..., None] + kc * np.sin(th)[..., None]
            + k[:, None] * kd * (1 - np.cos(th))[..., None])


def _towards(g, c, lo, hi, rng):
    """c (P, 3) farther than ``hi`` from the unit vector g moved along the geodesic from g to an
    angle U(lo, hi) (the others unchanged)."""
    far = _angles(c, g) > hi
    d = c - np.sum(c * g, axis=-1, keepdims=True) * g
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    phi = rng.uniform(lo, hi, len(c))[:, None]
    return np.where(far[:, None], np.cos(phi) * g + np.sin(phi) * d, c)


def _on_path(rng, paths, sigma):
    """Points of each scene's free path (``paths`` (P, L, 3), the obstacle space's point) plus
    N(0, σ²) noise."""
    i = rng.integers(paths.shape[1], size=len(paths))
    return paths[np.arange(len(paths)), i] + rng.normal(0, sigma, (len(paths), 3))


def _draw_discs(rng, g, paths, lo_hi, radius, speed):
    """Disc-like candidates on the unit sphere (S² discs, tool-axis cones): centre (P, 3), radius,
    angular velocity; 70 % of them on the free path (σ = 0.1), the rest within ``lo_hi[1]`` of g."""
    P = len(paths)
    c = _units(rng, (P,))
    on = rng.uniform(size=P) < ON_PATH
    cp = _on_path(rng, paths, 0.1)
    cp /= np.linalg.norm(cp, axis=-1, keepdims=True)
    c = np.where(on[:, None], cp, _towards(g, c, lo_hi[0], lo_hi[1], rng))
    r = rng.uniform(*radius, P)
    w = _units(rng, (P,)) * rng.uniform(*speed, P)[:, None]
    return {"centre": c, "radius": r, "w": w}


def _draw_shapes(rng, paths):
    """SE(3) candidates (P of them): kind 0 ball, 1 ellipsoid, 2 box, 3 capsule; the bounding-ball
    radius ``radius``, centre, velocity and the shape's parameters."""
    P = len(paths)
    c = np.stack([rng.uniform(-0.3, 0.5, P), rng.uniform(-0.35, 0.35, P), rng.uniform(-0.25, 0.25, P)], 1)
    on = rng.uniform(size=P) < ON_PATH
    c = np.where(on[:, None], _on_path(rng, paths, 0.04), c)
    v = _units(rng, (P,)) * rng.uniform(0.0, 0.1, P)[:, None]
    kind = rng.integers(4, size=P)
    q = SO3().random_point(rng, P)
    q = q * np.sign(q[:, :1] + 1e-300)
    ball = rng.uniform(0.05, 0.1, P)
    ax = rng.uniform(0.05, 0.1, (P, 3))
    e = rng.uniform(0.03, 0.07, (P, 3))
    rho = rng.choice([0.0, 0.01], P)
    d = _units(rng, (P,)) * rng.uniform(0.03, 0.08, P)[:, None]
    rc = rng.uniform(0.03, 0.06, P)
    radius = np.select([kind == 0, kind == 1, kind == 2, kind == 3],
                       [ball, ax.max(1), np.linalg.norm(e, axis=1) + rho, np.linalg.norm(d, axis=1) + rc])
    return {"centre": c, "radius": radius, "v": v, "kind": kind, "q": q, "ball": ball, "ax": ax, "e": e,
            "rho": rho, "d": d, "rc": rc}


def _se3_object(p, k):
    c, v, kind = p["centre"][k], p["v"][k], int(p["kind"][k])
    if kind == 0:
        return Ellipsoid(c, np.full(3, p["ball"][k]), velocity=v, influence=0.08)
    if kind == 1:
        return Ellipsoid(c, p["ax"][k], p["q"][k], velocity=v, influence=0.08)
    if kind == 2:
        return Box(c, p["e"][k], rounding=float(p["rho"][k]), wxyz=p["q"][k], velocity=v, influence=0.08)
    return Capsule(c - p["d"][k], c + p["d"][k], p["rc"][k], v, influence=0.08)


class _Space:
    """What the rejection test needs per manifold: the obstacle space's distance, the margins
    (goal and start, between obstacles), the centres' motion."""

    def __init__(self, name):
        self.name = name
        self.sphere = name != "SE3"
        self.m_end, self.m_pair = (0.03, 0.05) if self.sphere else (0.03, 0.03)

    def dist(self, a, b):
        return _angles(a, b) if self.sphere else np.linalg.norm(a - b, axis=-1)

    def track(self, p, times):
        if self.sphere:
            return _turned(p["centre"], p["w"], times)
        return p["centre"][:, None] + p["v"][:, None] * times[None, :, None]


def _tool_axis(q):
    return SO3().act(q, np.array([0.0, 0, 1.0]))


def random_scenes(name, n_obstacles, n_scenes, rng, move=2.0):
    """(starts (N, *point_shape), scenes: a list of N obstacle lists at t = 0).

    Batch rejection sampling: every pending scene draws ``CANDIDATES`` candidates per round for
    its next obstacle and keeps the first that is apart from the goal, the start (at t = 0) and the
    obstacles placed (at the ``N_TIMES`` sample times of the motion); a scene with no fit after
    ``ROUNDS`` rounds starts over from a new start. S²: discs (0.05 rad apart, 0.03 from the goal
    and start); SO(3): tool-axis cones (the same on the tool axis's sphere; with probability ½ the
    first one keeps the axis within 60–80° of the vertical, start and goal inside it by 0.05 rad and
    no keep-out cone within 0.05 of its boundary); SE(3): bounding balls 3 cm apart.
    """
    ds = curve_ds(name)
    sp = _Space(name)
    times = _sample_times(move)
    g_full = goal(name)
    g = _tool_axis(g_full) if name == "SO3" else (g_full[4:] if name == "SE3" else g_full)
    up = np.array([0.0, 0, 1.0])
    starts = np.empty((n_scenes,) + tuple(ds.manifold.point_shape))
    params: list = [None] * n_scenes          # per scene: (list of candidate dicts, index) per slot
    within = np.full(n_scenes, np.nan)        # SO(3): the keep-within cone's angle (NaN: none)
    todo = np.arange(n_scenes)
    while todo.size:
        B = todo.size
        x0 = random_starts(name, rng, B)
        starts[todo] = x0
        path = ds.rollout(x0, 0.02, 60)[:, 5:50]
        s0 = _tool_axis(x0) if name == "SO3" else (x0[:, 4:] if name == "SE3" else x0)
        paths = _tool_axis(path) if name == "SO3" else (path[..., 4:] if name == "SE3" else path)
        n_free = np.full(B, n_obstacles)
        if name == "SO3":
            ang = np.radians(rng.uniform(60, 80, B))
            ok = (rng.uniform(size=B) < 0.5) & (_angles(g, up) <= ang - 0.05) & (_angles(s0, up) <= ang - 0.05)
            within[todo] = np.where(ok, ang, np.nan)
            n_free = n_free - ok
        C = np.full((B, n_obstacles, N_TIMES, 3), np.nan)     # placed centres over time
        R = np.zeros((B, n_obstacles))
        chosen = [[] for _ in range(B)]
        failed = np.zeros(B, bool)
        for j in range(n_obstacles):
            need = np.where(~failed & (n_free > j))[0]
            for _ in range(ROUNDS):
                if need.size == 0:
                    break
                P = np.repeat(need, CANDIDATES)
                if name == "SE3":
                    p = _draw_shapes(rng, paths[P])
                else:
                    lim = 1.6 if name == "SO3" else 1.9
                    rad = (0.1, 0.25) if name == "SO3" else (0.08, 0.2)
                    p = _draw_discs(rng, g, paths[P], (0.2, lim), rad, (0.0, 0.3))
                Ct = sp.track(p, times)                                   # (P, T, 3)
                r = p["radius"]
                good = np.all(sp.dist(Ct, g) >= r[:, None] + sp.m_end, axis=1)
                good &= sp.dist(Ct[:, 0], s0[P]) >= r + sp.m_end
                if j:
                    dd = sp.dist(Ct[:, None], C[P, :j])                   # (P, j, T)
                    good &= np.all(dd >= r[:, None, None] + R[P, :j, None] + sp.m_pair, axis=(1, 2))
                if name == "SO3":
                    wa = within[todo[P]]
                    good &= np.isnan(wa) | np.all(_angles(Ct, up) < (wa - r - 0.05)[:, None], axis=1)
                good = good.reshape(-1, CANDIDATES)
                hit = good.any(1)
                first = good.argmax(1)
                for b, k in zip(need[hit], np.arange(need.size)[hit] * CANDIDATES + first[hit]):
                    C[b, j], R[b, j] = Ct[k], r[k]
                    chosen[b].append((p, k))
                need = need[~hit]
            failed[need] = True
        for b in np.where(~failed)[0]:
            params[todo[b]] = chosen[b]
        todo = todo[failed]
    scenes = []
    for i, ch in enumerate(params):
        if name == "SE3":
            sc = [_se3_object(p, k) for p, k in ch]
        elif name == "S2":
            sc = [GeodesicDisc(p["centre"][k], float(p["radius"][k]), p["w"][k], influence=0.15) for p, k in ch]
        else:
            sc = [ToolAxisCone(p["centre"][k], float(p["radius"][k]), keep_within=False, angular_velocity=p["w"][k],
                               influence=0.15) for p, k in ch]
            if np.isfinite(within[i]):
                sc = [ToolAxisCone(up, float(within[i]), keep_within=True, influence=0.15)] + sc
        scenes.append(sc)
    return starts, scenes


def scenes_at(ods, scenes, t, move, theta0=None):
    """Θ (N, n_θ) of every scene at time t: moved until ``move``, then at rest."""
    th0 = np.stack([ods.pack(sc) for sc in scenes]) if theta0 is None else theta0
    return ods.advance(th0, min(t, move), stop=t >= move)


def _stopped(o):
    z = np.zeros(3)
    if hasattr(o, "start_velocities"):
        return replace(o, start_velocities=np.zeros_like(o.start_velocities), end_velocities=np.zeros_like(o.end_velocities))
    kw = {"angular_velocity": z}
    if hasattr(o, "velocity"):
        kw["velocity"] = z
    return replace(o, **kw)


def theta_schedule(ods, scenes, n_steps, dt, move):
    """Θ per step for :meth:`ObstacleDS.rollout` (only the steps up to ``move`` differ)."""
    k_move = int(math.ceil(move / dt))
    th0 = np.stack([ods.pack(sc) for sc in scenes])
    cache = {}

    def at(t):
        k = min(int(round(t / dt)), k_move)
        if k not in cache:
            cache[k] = scenes_at(ods, scenes, k * dt, move, th0)
        return cache[k]
    return at


# -- metrics -------------------------------------------------------------------------------------
def evaluate_set(name, n_obstacles, n_scenes, rng, n_steps=500, move=2.0, tol=0.02, bias=0.2):
    ds = curve_ds(name)
    M = ds.manifold
    starts, scenes = random_scenes(name, n_obstacles, n_scenes, rng, move)
    ods = ObstacleDS(ds, [], capacity=CAPACITY[name], bias=bias)
    t0 = time.perf_counter()
    X, hmin = ods.rollout(starts, DT, n_steps, obstacles_at=theta_schedule(ods, scenes, n_steps, DT, move),
                          return_clearance=True)
    t_roll = time.perf_counter() - t0
    free = ds.rollout(starts, DT, n_steps)
    g = goal(name)
    B = X.shape[0]
    d_end = M.dist(X[:, -1], np.broadcast_to(g, X[:, -1].shape))
    pen = hmin.min(axis=1) < 0.0
    success = (d_end < tol) & ~pen
    seg = lambda T: M.dist(T[:, :-1].reshape((-1,) + T.shape[2:]), T[:, 1:].reshape((-1,) + T.shape[2:])).reshape(B, -1)  # noqa: E731
    L_obs, L_free = seg(X).sum(1), seg(free).sum(1)
    dists = M.dist(X.reshape((-1,) + X.shape[2:]), np.broadcast_to(g, X.reshape((-1,) + X.shape[2:]).shape)).reshape(B, -1)
    reached = dists < tol
    t_goal = np.where(reached.any(1), reached.argmax(1) * DT, np.nan)
    # failures: stalled near an obstacle (saddle / pinned) or slow
    th_end = scenes_at(ods, scenes, n_steps * DT, move)
    f_end, h_end = ods.modulate(X[:, -1], ds(X[:, -1]), th_end)
    speed = np.sqrt(np.maximum(M.inner(X[:, -1], f_end, f_end), 0.0))
    infl = np.array([max(o.influence for o in sc) for sc in scenes])
    near = h_end.min(axis=1) < infl
    stalled = ~success & (speed < 1e-3) & near
    return {
        "manifold": name, "obstacles": n_obstacles, "scenes": B,
        "penetrations": int(pen.sum()), "success": float(success.mean()),
        "stalled": float(stalled.mean()), "slow": float((~success & ~stalled).mean()),
        "extra_path_median": float(np.median(L_obs / L_free - 1.0)),
        "extra_path_p90": float(np.quantile(L_obs / L_free - 1.0, 0.9)),
        "time_to_goal_median_s": float(np.nanmedian(t_goal)) if np.isfinite(t_goal).any() else None,
        "time_to_goal_free_median_s": float(np.median(np.where((M.dist(free.reshape((-1,) + free.shape[2:]),
                                                                  np.broadcast_to(g, free.reshape((-1,) + free.shape[2:]).shape)).reshape(B, -1) < tol).any(1),
                                                        (M.dist(free.reshape((-1,) + free.shape[2:]),
                                                                np.broadcast_to(g, free.reshape((-1,) + free.shape[2:]).shape)).reshape(B, -1) < tol).argmax(1) * DT, np.nan))),
        "min_clearance": float(hmin.min()), "rollout_s": t_roll,
        "_X": X, "_scenes": scenes, "_starts": starts, "_ods": ods,
    }


def query_cost(name, n_points=1000, repeats=20):
    """µs per point of the DS graph alone and with the modulation of 10 active obstacles, each
    one compiled function mapped over ``n_points`` (the call overhead shared by all points)."""
    ds = curve_ds(name)
    M = ds.manifold
    F = ds.function()
    rng = np.random.default_rng(1)
    if name == "SE3":      # 10 moving balls
        scenes = [[Ellipsoid(c, np.full(3, 0.05), velocity=[0.05, 0, 0]) for c in rng.uniform(-0.3, 0.3, (10, 3))]]
    else:
        scenes = random_scenes(name, 10, 1, rng)[1]
    ods = ObstacleDS(ds, scenes[0], capacity=QUERY_CAPACITY[name])
    th = ods.theta
    mod = modulation_function(M, ods.capacity)
    x = ca.SX.sym("x", F.size1_in(0))
    P = ca.SX.sym("P", F.nnz_in(1))
    TH = ca.SX.sym("th", th.size)
    f = F(x, P)[0]
    alone = ca.Function(f"bench_obs_{name}_ds", [x, P], [f])
    both = ca.Function(f"bench_obs_{name}_mod", [x, P, TH], [mod(x, f, TH, ods.settings)[0]])
    A = alone.map(f"{alone.name()}_map", "serial", n_points, [1], [])
    Bf = both.map(f"{both.name()}_map", "serial", n_points, [1, 2], [])
    lib = compile_cached([A, Bf], f"bench_obstacles_{name}", flags=C_FLAGS)
    X = random_starts(name, rng, n_points)
    cols = ca.DM(X.T)
    Pv = ca.DM(ds.param_vector)
    tv = ca.DM(th)
    fa, fb = lib[A.name()], lib[Bf.name()]

    def best(fn):
        fn()
        out = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            out = min(out, time.perf_counter() - t0)
        return out * 1e6 / n_points
    ta = best(lambda: fa(cols, Pv))
    tb = best(lambda: fb(cols, Pv, tv))
    return {"ds_us": ta, "ds_with_10_us": tb, "ratio": tb / ta, "capacity": ods.capacity}


# -- figures --------------------------------------------------------------------------------------
def plot_s2(res, path):
    import matplotlib  # optional: figures only
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # optional: figures only
    ods, scenes, X = res["_ods"], res["_scenes"], res["_X"]
    k = int(np.argmax([len(s) for s in scenes]))
    sc = [_stopped(o.moved(2.0)) for o in scenes[k]]
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(111, projection="3d")
    plot_sphere(ax, alpha=0.35)
    view = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
    # the field on a grid of the visible hemisphere
    th, ph = np.meshgrid(np.linspace(0.05, 1.9, 16), np.linspace(0, 2 * np.pi, 32, endpoint=False), indexing="ij")
    P = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    h = ods.clearance(P, sc) if sc else np.full((len(P), 1), FAR)
    P = P[(h.min(1) > 0)]
    F = ods(P, sc)
    F = 0.06 * F / np.maximum(np.linalg.norm(F, axis=1, keepdims=True), 1e-9)
    ax.quiver(*P.T, *F.T, color="0.3", linewidth=0.6)
    for o in sc:
        t = np.linspace(0, 2 * np.pi, 80)
        e1 = np.cross(o.centre, [1.0, 0, 0] if abs(o.centre[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(o.centre, e1)
        ring = (np.cos(o.radius) * o.centre[None] + np.sin(o.radius) * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2))
        ax.plot(*ring.T * 1.003, color="crimson", lw=1.5)
    for j in range(min(40, X.shape[0])):
        ax.plot(*X[j].T * 1.004, color="tab:blue", lw=0.7, alpha=0.7)
    ax.plot(*X[k].T * 1.006, color="navy", lw=1.6)
    ax.scatter(*goal("S2"), color="k", s=20)
    ax.view_init(elev=35, azim=-55)
    ax.set_axis_off()
    ax.set_title(f"S²: DS around {len(sc)} discs (final poses), {min(40, X.shape[0])} rollouts")
    save_figure(fig, path)
    del view


def plot_se3(res, path):
    import matplotlib  # optional: figures only
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # optional: figures only
    X, scenes = res["_X"], res["_scenes"]
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, k in zip(axes, range(3)):
        for t, alpha in ((0.0, 0.25), (2.0, 0.8)):
            for o in scenes[k]:
                o = o.moved(t)
                c = _centre(o)
                r = o.semi_axes.max() if hasattr(o, "semi_axes") else (o.radii[0] + 0.5 * np.linalg.norm(o.ends[0] - o.starts[0])
                                                                       if hasattr(o, "radii") else np.linalg.norm(o.half_extents))
                ax.add_patch(plt.Circle(c[:2], r, color="crimson", alpha=alpha * 0.5))
        ax.plot(X[k][:, 4], X[k][:, 5], color="navy")
        ax.plot(*goal("SE3")[4:6], "k*")
        ax.set_aspect("equal")
        ax.set_xlim(-0.5, 0.6)
        ax.set_ylim(-0.45, 0.45)
        ax.set_title(f"scene {k}: gripper path (x, y)")
    save_figure(fig, path)


def run(args) -> int:
    rng = np.random.default_rng(args.seed)
    names = [m for m in args.manifolds.split(",") if m]
    bad = [m for m in names if m not in MANIFOLDS]
    if bad or args.scenes < 1 or args.steps < 1:
        raise SystemExit(f"cdsm bench obstacles: manifolds must be among {show(list(MANIFOLDS))}, "
                         f"--scenes and --steps ≥ 1 (got {show(bad)}, {show(args.scenes)}, {show(args.steps)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, figs = [], []
    for name in names:
        q = query_cost(name)
        for n in COUNTS:
            r = evaluate_set(name, n, args.scenes, rng, args.steps, args.move, args.tol)
            r.update({"query_ds_us": q["ds_us"], "query_with_10_us": q["ds_with_10_us"], "query_ratio": q["ratio"]})
            if not args.no_plots and n == 10:
                p = out / f"obstacles_{name}.png"
                if name == "S2":
                    plot_s2(r, p)
                    figs.append(str(p))
                elif name == "SE3":
                    plot_se3(r, p)
                    figs.append(str(p))
            rows.append({k: v for k, v in r.items() if not k.startswith("_")})
            print(f"  {name} × {n}: {r['scenes']} scenes, {r['rollout_s']:.1f} s", flush=True)
    hdr = ("| manifold | obstacles | scenes | penetrations | success | stalled | extra path (median / p90) "
           "| time to goal [s] (free) | min clearance | query [µs] alone → 10 obstacles (ratio) |")
    lines = [hdr, "|" + "---|" * 10]
    for r in rows:
        lines.append(f"| {r['manifold']} | {r['obstacles']} | {r['scenes']} | {r['penetrations']} | {r['success']:.3f} "
                     f"| {r['stalled']:.3f} | {r['extra_path_median']:.3f} / {r['extra_path_p90']:.3f} "
                     f"| {r['time_to_goal_median_s'] if r['time_to_goal_median_s'] is None else round(r['time_to_goal_median_s'], 2)} "
                     f"({r['time_to_goal_free_median_s']:.2f}) | {r['min_clearance']:.2e} "
                     f"| {r['query_ds_us']:.2f} → {r['query_with_10_us']:.2f} ({r['query_ratio']:.2f}) |")
    table = "\n".join(lines)
    print(table)
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]},
           "args": {k: v for k, v in vars(args).items() if k != "func"},
           "sets": rows, "penetrations": {f"{r['manifold']}x{r['obstacles']}": r["penetrations"] for r in rows},
           "figures": figs}
    atomic_write_text(out / "bench_obstacles.json", json.dumps(doc, indent=1))
    atomic_write_text(out / "table.md", table + "\n")
    print(f"wrote {out / 'bench_obstacles.json'}")
    return 0 if all(r["penetrations"] == 0 for r in rows) else 1
