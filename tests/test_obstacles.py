"""Obstacle modulation (issue 24): the defining functions against independent formulas (numpy
closest points, scipy Rotation), impenetrability over random moving scenes (and the unmodulated DS
does penetrate, so the count can fail), continuity by two-scale finite differences, identity
beyond the influence distance, the rotation of SE(3) untouched, C = CasADi's VM, batches =
single points, thread safety, bad input."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import cdsm_casadi as cd
from cdsm_casadi.extensions.obstacles import (Ball, Box, Capsule, CapsuleUnion, Ellipsoid, GeodesicDisc,
                                              ObstacleDS, ToolAxisCone)
from cdsm_casadi.frontends.bench import obstacles as bo

#: the graph's defining functions are closed forms: round-off only
EXACT = 1e-9


def _line_ds():
    M = cd.Euclidean(3)
    c = cd.BezierCurve(M, np.array([[0.0, 0, 0]]), np.array([[0.5, 0, 0]]), np.array([[1.0, 0, 0]]))
    return cd.CurveDS(c, 1.0, 3.0, 8.0)


def _box_dist(p, c, R, e, rho):
    q = (p - c) @ R            # Rᵀ (p − c), row-wise
    return np.linalg.norm(q - np.clip(q, -e, e), axis=1) - rho


def _capsule_dist(p, a, b, r):
    t = np.linspace(0, 1, 20001)
    seg = a + t[:, None] * (b - a)
    return np.min(np.linalg.norm(p[:, None] - seg[None], axis=2), axis=1) - r


def test_r3_distances_match_independent_formulas():
    rng = np.random.default_rng(0)
    q = Rotation.random(random_state=1)
    wxyz = np.roll(q.as_quat(), 1)
    c = np.array([0.2, -0.1, 0.3])
    obs = [Ball(c, 0.1), Box(c + 1, [0.1, 0.2, 0.05], 0.02, wxyz), Capsule(c - 1, c - 1 + [0.3, 0.1, 0], 0.05),
           Ellipsoid(c + [1, -1, 0], [0.1, 0.2, 0.3], wxyz)]
    ods = ObstacleDS(_line_ds(), obs)
    P = rng.uniform(-1.5, 1.5, (200, 3)) + c
    h = ods.clearance(P)
    # slot order: ellipsoids (ball, ellipsoid), box, capsules
    np.testing.assert_allclose(h[:, 0], np.linalg.norm(P - c, axis=1) - 0.1, atol=EXACT)
    np.testing.assert_allclose(h[:, 2], _box_dist(P, c + 1, q.as_matrix(), np.array([0.1, 0.2, 0.05]), 0.02), atol=EXACT)
    # the capsule oracle samples the segment at 1/20000 of 0.32 m: its error ≤ (1.6e-5)²/(2 · 0.05)
    np.testing.assert_allclose(h[:, 3], _capsule_dist(P, c - 1, c - 1 + np.array([0.3, 0.1, 0]), 0.05), atol=1e-8)
    # ellipsoid: radial distance, 0 on the surface, sign = inside/outside, ≥ the true distance
    Q = (P - (c + [1, -1, 0])) @ q.as_matrix()
    rad = np.linalg.norm(Q / [0.1, 0.2, 0.3], axis=1)
    np.testing.assert_array_equal(h[:, 1] > 0, rad > 1)
    surf = Q / rad[:, None]
    np.testing.assert_allclose(h[:, 1], np.linalg.norm(Q - surf, axis=1) * np.sign(rad - 1), atol=EXACT)


def test_union_is_a_conservative_smooth_min():
    pts = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.3, 0.25, 0]])
    arm = CapsuleUnion.from_keypoints(pts, 0.05)
    ods = ObstacleDS(_line_ds(), [arm])
    P = np.random.default_rng(2).uniform(-0.3, 0.6, (300, 3))
    h = ods.clearance(P)[:, 0]
    hk = np.stack([_capsule_dist(P, pts[0], pts[1], 0.05), _capsule_dist(P, pts[1], pts[2], 0.05)], 1)
    m = hk.min(1)
    assert np.all(h <= m + 1e-8) and np.all(h >= m - arm.smoothing * math.log(2) - 1e-8)


def test_s2_disc_and_so3_cone_are_the_manifolds_distances():
    rng = np.random.default_rng(3)
    S = cd.Sphere()
    c = np.array([0.0, 0.6, 0.8])
    ds2 = bo.curve_ds("S2")
    ods = ObstacleDS(ds2, [GeodesicDisc(c, 0.3)])
    X = S.random_point(rng, 100)
    np.testing.assert_allclose(ods.clearance(X)[:, 0], S.dist(X, np.broadcast_to(c, X.shape)) - 0.3, atol=EXACT)
    # SO(3): |h| = rotation angle to the boundary (scipy), both signs
    for keep_within in (True, False):
        cone = ToolAxisCone([0, 0, 1.0], math.radians(30), keep_within=keep_within)
        ods3 = ObstacleDS(bo.curve_ds("SO3"), [cone])
        R = Rotation.random(50, random_state=4)
        Q = np.roll(R.as_quat(), 1, axis=1)
        h = ods3.clearance(Q)[:, 0]
        z = R.apply([0, 0, 1.0])
        ang = np.arccos(np.clip(z[:, 2], -1, 1))
        np.testing.assert_allclose(h, (math.radians(30) - ang) * (1 if keep_within else -1), atol=1e-8)
        # moving by |h| towards the boundary (about z × up, world frame) lands on it
        axis = np.cross(z, [0, 0, 1.0])
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        step = Rotation.from_rotvec(axis * (ang - math.radians(30))[:, None]) * R
        z2 = step.apply([0, 0, 1.0])
        np.testing.assert_allclose(np.arccos(np.clip(z2[:, 2], -1, 1)), math.radians(30), atol=1e-8)
        np.testing.assert_allclose((step * R.inv()).magnitude(), np.abs(h), atol=1e-8)


def _penetrations(name, n_obs, n_scenes, seed, modulate=True, steps=400):
    rng = np.random.default_rng(seed)
    starts, scenes = bo.random_scenes(name, n_obs, n_scenes, rng, move=2.0)
    ds = bo.curve_ds(name)
    ods = ObstacleDS(ds, [], capacity=bo.CAPACITY[name])
    at = bo.theta_schedule(ods, scenes, steps, bo.DT, 2.0)
    if modulate:
        _, hmin = ods.rollout(starts, bo.DT, steps, obstacles_at=at, return_clearance=True)
    else:
        X = ds.rollout(starts, bo.DT, steps)
        hmin = np.stack([ods.clearance(X[:, k], at(k * bo.DT)).min(1) for k in range(steps + 1)], 1)
    return int((hmin.min(1) < 0).sum()), hmin


@pytest.mark.parametrize("name", ["S2", "SO3", "SE3"])
def test_no_start_outside_enters_a_moving_obstacle(name):
    pen, hmin = _penetrations(name, 10, 60, seed=10)
    assert pen == 0, f"{pen} penetrations, min h {hmin.min()}"
    # and the count can fail: the same scenes without modulation are entered
    pen_free, _ = _penetrations(name, 10, 60, seed=10, modulate=False)
    assert pen_free > 0


def test_velocity_is_continuous_and_untouched_far_away():
    rng = np.random.default_rng(5)
    ds = bo.curve_ds("SE3")
    M = ds.manifold
    obs = [Ball([0.0, 0.0, 0.0], 0.08, [0.05, 0, 0], influence=0.1),
           Box([0.2, 0.1, 0], [0.04, 0.04, 0.04], 0.01, influence=0.1),
           CapsuleUnion.from_keypoints([[0.1, -0.2, 0], [0.2, -0.1, 0.05], [0.3, -0.2, 0]], 0.04)]
    ods = ObstacleDS(ds, obs)
    X = M.exp(np.broadcast_to(bo.goal("SE3"), (400, 7)),
              np.concatenate([rng.normal(0, 0.3, (400, 3)), rng.uniform(-0.5, 0.2, (400, 3))], 1))
    X = X[ods.clearance(X).min(1) > 1e-3]
    # two-scale finite differences: a continuous (Lipschitz) field's change shrinks with the step
    e = rng.normal(size=(len(X), 6))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    f0 = ods(X)
    d1 = np.linalg.norm(ods(M.exp(X, 1e-4 * e)) - f0, axis=1)
    d2 = np.linalg.norm(ods(M.exp(X, 1e-6 * e)) - f0, axis=1)
    big = d1 > 1e-9
    assert np.all(d2[big] < 0.05 * d1[big] + 1e-12), np.max(d2[big] / d1[big])
    # beyond every influence distance the DS is untouched, exactly; the rotation part always
    far = ods.clearance(X).min(1) > 0.1
    np.testing.assert_array_equal(ods(X[far]), ds(X[far]))
    np.testing.assert_array_equal(ods(X)[:, :3], ds(X)[:, :3])


def test_on_the_boundary_the_relative_normal_velocity_vanishes():
    ds = _line_ds()
    v = np.array([0.1, -0.2, 0.05])
    ods = ObstacleDS(ds, [Ball([0.5, 0, 0], 0.1, v, influence=0.1)])
    n = np.random.default_rng(6).normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    P = np.array([0.5, 0, 0]) + 0.1 * n
    rel = ods(P) - v
    np.testing.assert_allclose(np.sum(rel * n, axis=1), 0.0, atol=1e-12)


def test_batch_c_vm_and_threads_agree():
    ds = bo.curve_ds("S2")
    rng = np.random.default_rng(7)
    starts, scenes = bo.random_scenes("S2", 3, 1, rng)
    a = ObstacleDS(ds, scenes[0])
    b = ObstacleDS(ds, scenes[0], compile=False)
    X = cd.Sphere().random_point(rng, 300)
    Fa = a(X)
    np.testing.assert_allclose(Fa, b(X), atol=1e-12)
    np.testing.assert_allclose(np.stack([a(x) for x in X[:20]]), Fa[:20], atol=1e-14)
    other = bo.random_scenes("S2", 10, 1, rng)[1][0]
    want = a(X, other)
    res = {}

    def work(k):
        res[k] = a(X, other) if k % 2 else a(X)
    ts = [threading.Thread(target=work, args=(k,)) for k in range(6)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    for k, r in res.items():
        np.testing.assert_array_equal(r, want if k % 2 else Fa)


def test_bad_input_raises_value_errors():
    ds = _line_ds()
    with pytest.raises(ValueError, match="radius"):
        Ball([0, 0, 0], -1.0)
    with pytest.raises(ValueError, match="unit"):
        GeodesicDisc([0, 0, 2.0], 0.1)
    with pytest.raises(ValueError, match="lives on S2"):
        ObstacleDS(ds, [GeodesicDisc([0, 0, 1.0], 0.1)])
    with pytest.raises(ValueError, match="capacity"):
        ObstacleDS(ds, [], capacity={"box": 1}).update([Box([0, 0, 0], [1, 1, 1])] * 2)
    with pytest.raises(ValueError, match="no obstacles on"):
        ObstacleDS(cd.CurveDS(cd.BezierCurve(cd.Euclidean(2), np.zeros((1, 2)), np.ones((1, 2)), np.ones((1, 2)))))
    with pytest.raises(ValueError, match="dt"):
        ObstacleDS(ds, []).rollout(np.zeros(3), -0.1, 3)


def test_bench_obstacles_tiny(tmp_path):
    from cdsm_casadi.frontends.cli import main
    import json
    rc = main(["bench", "obstacles", "--scenes", "4", "--steps", "200", "--manifolds", "S2", "--out", str(tmp_path)])
    doc = json.loads((tmp_path / "bench_obstacles.json").read_text())
    assert rc == 0 and set(doc["penetrations"]) == {"S2x1", "S2x3", "S2x10"}
    assert all(v == 0 for v in doc["penetrations"].values())
    assert (tmp_path / "obstacles_S2.png").exists()
