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


def test_on_the_boundary_the_relative_normal_velocity_vanishes_without_the_barrier():
    ds = _line_ds()
    v = np.array([0.1, -0.2, 0.05])
    ods = ObstacleDS(ds, [Ball([0.5, 0, 0], 0.1, v, influence=0.1)], barrier=0.0)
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


#: SE(3) scenes of ``cdsm bench obstacles`` (seed 0, sets 1 and 3 obstacles: scenes 192, 668 and
#: 98, 815) whose rollouts went inside an obstacle by up to 2.5e-6 m before the barrier: points held
#: at a saddle, where the translation of SE(3)'s exp (turning with the twist's rotation) drifts in
#: by O(dt²) per step while h → 0. (start, [(kind, fields)])
_PENETRATING_SE3 = \
    [([0.9378175604987765, -0.027766169377577504, -0.08200386946364217, -0.33615863584208194,
       -0.2345238634245555, -0.012039295671208221, 0.09766942143207112],
      [('Box',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [0.13156562990118234, -0.052053780483811894, 0.02156897684469994],
         'half_extents': [0.06958460214393047, 0.05264298804445801, 0.03305038500179653],
         'influence': 0.08,
         'rounding': 0.01,
         'velocity': [0.012208433142828991, 0.0005077556994166051, -0.03741184462361707],
         'wxyz': [0.7064202350290044, -0.06233746163502734, 0.6846686055214345, 0.1682658403592429]})]),
     ([0.9328540814369142, 0.04907315578071003, 0.12162362408884007, -0.3355335783371165, -0.2947567459255617,
       -0.052027672093502335, -0.08144148907758796],
      [('Box',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [0.17288471750744785, -0.0008900047330891621, -0.030435120605778333],
         'half_extents': [0.049898359901553724, 0.04150072245945535, 0.05683968664321924],
         'influence': 0.08,
         'rounding': 0.01,
         'velocity': [-0.04700921571719972, -0.010517421966615464, -0.018124135409555302],
         'wxyz': [0.2630733405387743, 0.49994915445198745, -0.5434238706425794, 0.6209136471977003]})]),
     ([0.910097381038453, 0.12618773987728393, 0.02681685062204913, -0.39380232078331695, -0.16948086276078939,
       0.014089209427175668, 0.05025890042910059],
      [('Box',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [-0.0687925652217152, -0.20722909649016868, -0.20756654756174125],
         'half_extents': [0.03394387219315835, 0.03760105244071201, 0.0684341698420686],
         'influence': 0.08,
         'rounding': 0.0,
         'velocity': [-6.153077941380985e-05, 0.04215442974475991, -0.04142438449917798],
         'wxyz': [0.8018773241773606, 0.536923029065008, -0.24378202299614207, -0.09631585068783556]}),
       ('Box',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [0.03075851065232124, -0.011329863278918748, 0.004040136890809216],
         'half_extents': [0.06961140683829822, 0.0659901911892477, 0.061268619617221],
         'influence': 0.08,
         'rounding': 0.01,
         'velocity': [-0.029598842161449118, 0.018621834121215024, -0.01710323224889688],
         'wxyz': [0.06382819853689664, -0.17790722137390746, 0.020987520177744266, 0.9817507349889476]}),
       ('Ellipsoid',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [0.1917583598722467, 0.11743837033252907, 0.15500778054594871],
         'influence': 0.08,
         'semi_axes': [0.052306099042113, 0.06409692500989385, 0.051158919675780255],
         'velocity': [-0.01772152975197047, -0.018267772125078605, -0.028331439616445117],
         'wxyz': [0.14954094886043692, -0.2642278275279627, -0.6665749845794514, 0.6808075717166177]})]),
     ([0.9094249272693736, 0.032774455361621435, 0.17606412760453166, -0.3753312666268275, -0.3423940188053368,
       0.0295434033340697, -0.11550150205372384],
      [('Box',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [-0.0790931555657769, -0.02210830431296951, -0.06387921923142612],
         'half_extents': [0.045727481509005796, 0.06909594660533563, 0.04605038705902481],
         'influence': 0.08,
         'rounding': 0.01,
         'velocity': [-0.04405602783267207, 0.0032063289105243808, 0.006066860801314666],
         'wxyz': [0.6306179168282985, -0.1423790546207402, -0.3733761109946934, -0.6653116018219735]}),
       ('Box',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [0.2189330775467037, -0.3073899009110509, -0.24430797476221028],
         'half_extents': [0.05961512309236461, 0.05211210640901785, 0.04870964449261382],
         'influence': 0.08,
         'rounding': 0.01,
         'velocity': [0.05470217618440249, 0.04500969101233279, 0.013747502986612732],
         'wxyz': [0.4736818742146318, 0.38860041157614494, 0.6503781797470867, 0.4490249719917933]}),
       ('Ellipsoid',
        {'angular_velocity': [0.0, 0.0, 0.0],
         'centre': [0.14224544246950777, 0.00010041139685466535, -0.056732258553694195],
         'influence': 0.08,
         'semi_axes': [0.0726677280751464, 0.0726677280751464, 0.0726677280751464],
         'velocity': [0.03524103744071098, -0.02080715863628953, -0.06589220771915445],
         'wxyz': [1.0, 0.0, 0.0, 0.0]})])]

def _penetrating_scenes():
    kinds = {"Box": Box, "Ellipsoid": Ellipsoid, "CapsuleUnion": CapsuleUnion}
    starts = np.array([s for s, _ in _PENETRATING_SE3])
    scenes = [[kinds[k](**{f: (np.array(v) if isinstance(v, list) else v) for f, v in kw.items()}) for k, kw in obs]
              for _, obs in _PENETRATING_SE3]
    return starts, scenes


@pytest.mark.parametrize("barrier", [None, 0.0])
def test_the_barrier_keeps_the_worst_bench_scenes_outside(barrier):
    """(a'): the discrete-time guarantee on the scenes that broke the plain modulation; the same
    scenes without the barrier (κ = 0) go inside, so the first case can fail."""
    starts, scenes = _penetrating_scenes()
    ds = bo.curve_ds("SE3")
    kw = {} if barrier is None else {"barrier": barrier}
    ods = ObstacleDS(ds, [], capacity=bo.CAPACITY["SE3"], **kw)
    at = bo.theta_schedule(ods, scenes, 500, bo.DT, 2.0)
    _, hmin = ods.rollout(starts, bo.DT, 500, obstacles_at=at, return_clearance=True)
    if barrier is None:
        # a point held at a saddle rests near h ≈ κ r / 2 = 4 mm: far above the O(dt²) drift
        assert hmin.min() > 1e-3, hmin.min(1)
    else:
        assert (hmin.min(1) < 0).sum() >= 2, hmin.min(1)


def test_on_a_boundary_the_barrier_is_the_outward_speed():
    """The relative normal speed on a ball's boundary is κ(|f − v| + |v|) (f from the DS itself)."""
    ds = _line_ds()
    v = np.array([0.1, -0.2, 0.05])
    n = np.random.default_rng(8).normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    P = np.array([0.5, 0, 0]) + 0.1 * n
    f = ds(P)
    for kappa in (0.1, 0.3):
        ods = ObstacleDS(ds, [Ball([0.5, 0, 0], 0.1, v, influence=0.1)], barrier=kappa)
        rel = np.sum((ods(P) - v) * n, axis=1)
        np.testing.assert_allclose(rel, kappa * (np.linalg.norm(f - v, axis=1) + np.linalg.norm(v)), atol=1e-12)


@pytest.mark.parametrize("name", ["S2", "SO3"])
def test_the_sine_distance_keeps_the_influence_band_exact(name):
    """ψ on sin h (no atan2): the DS untouched, bit for bit, where the exact h ≥ r, and changed
    just inside r."""
    rng = np.random.default_rng(9)
    ds = bo.curve_ds(name)
    M = ds.manifold
    if name == "S2":
        obs = [GeodesicDisc([0.0, 0.6, 0.8], 0.3, [0.0, 0.0, 0.2], influence=0.2)]
    else:
        obs = [ToolAxisCone([0.0, 0.6, 0.8], 0.3, keep_within=False, influence=0.2),
               ToolAxisCone([0, 0, 1.0], 1.2, keep_within=True, influence=0.2)]
    ods = ObstacleDS(ds, obs)
    X = M.random_point(rng, 4000)
    h = ods.clearance(X).min(1)
    out, band = h >= 0.2, (h > 0.0) & (h < 0.19)
    assert out.sum() > 100 and band.sum() > 100
    np.testing.assert_array_equal(ods(X[out]), ds(X[out]))
    assert np.all(np.linalg.norm(ods(X[band]) - ds(X[band]), axis=1) > 0)


def test_the_graph_grows_linearly_with_the_slots():
    """O(K) weights: the instructions added by slots 4 → 8 are twice those of 2 → 4 (KZ's
    product weights grow quadratically)."""
    from cdsm_casadi.extensions.obstacles import modulation_function
    n = [modulation_function(cd.Sphere(), {"disc": k}).n_instructions() for k in (2, 4, 8)]
    assert abs((n[2] - n[1]) - 2 * (n[1] - n[0])) <= 0.05 * (n[2] - n[1]), n


@pytest.mark.parametrize("name", ["S2", "SO3", "SE3"])
def test_random_scenes_keep_their_separation_rules(name):
    """The batch sampler's scenes, checked one obstacle at a time with each kind's own moved()."""
    rng = np.random.default_rng(11)
    starts, scenes = bo.random_scenes(name, 10, 20, rng)
    g = bo.goal(name)
    for x0, sc in zip(starts, scenes):
        assert len(sc) == 10
        for t in np.linspace(0, 2.0, 9):
            moved = [o.moved(t) for o in sc]
            if name == "SE3":
                c = np.array([bo._centre(o) for o in moved])
                assert np.all(np.linalg.norm(c - g[4:], axis=1) > 0.03)
            elif name == "S2":
                c = np.array([o.centre for o in moved])
                r = np.array([o.radius for o in moved])
                ang = np.arccos(np.clip(c @ g, -1, 1))
                assert np.all(ang >= r + 0.03 - 1e-12)
                pair = np.arccos(np.clip(c @ c.T, -1, 1)) - r[:, None] - r[None]
                assert np.all(pair[~np.eye(10, dtype=bool)] >= 0.05 - 1e-12)
        ods = ObstacleDS(bo.curve_ds(name), sc, capacity=bo.CAPACITY[name])
        assert ods.clearance(x0).min() > 0


#: the SO(3) scene of the first bench (seed 0, 3 cones, scene 220) that went inside by 9.6e-6 rad: a point
#: pressed against a turning cone while sliding along it. (start, cones)
_PENETRATING_SO3 = \
    ([0.8420629646993291, 0.5239031951242019, 0.1141735115318673, 0.05847918334682302],
     [{'angle': 1.3336549953381003,
       'angular_velocity': [0.0, 0.0, 0.0],
       'axis': [0.0, 0.0, 1.0],
       'influence': 0.15,
       'keep_within': True},
      {'angle': 0.1796599483248683,
       'angular_velocity': [-0.0416840836408436, 0.037087315755812734, 0.2484445956478285],
       'axis': [0.2910846393203056, -0.7475912981916656, 0.5969731850090653],
       'influence': 0.15,
       'keep_within': False},
      {'angle': 0.2446061059897139,
       'angular_velocity': [-0.08119137634717447, -0.17718085591413102, -0.032677437385880706],
       'axis': [0.15361108744573673, -0.36952132734753335, 0.9164374623775784],
       'influence': 0.15,
       'keep_within': False}])


def test_the_barrier_keeps_the_worst_so3_scene_outside():
    start, cones = _PENETRATING_SO3
    scene = [ToolAxisCone(**c) for c in cones]
    ods = ObstacleDS(bo.curve_ds("SO3"), [], capacity=bo.CAPACITY["SO3"])
    at = bo.theta_schedule(ods, [scene], 500, bo.DT, 2.0)
    _, hmin = ods.rollout(np.array([start]), bo.DT, 500, obstacles_at=at, return_clearance=True)
    # held against the turning cone it rests near κ r / 2 ≈ 7 mm, far above the O(dt²) drift
    assert hmin.min() > 1e-3, hmin.min()
