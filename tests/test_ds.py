"""The curve-induced DS: projection against brute force, Gauss' lemma, goal, cut locus,
Lyapunov decrease and convergence on S², SO(3), SE(3), SPD(3) and ℝ²."""
from __future__ import annotations

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.frontends.datasets import random_curve  # noqa: F401 (other test files import it from here)
from cdsm_casadi import SE3, SO3, Euclidean, Sphere
from cdsm_casadi.curves.curve import BezierCurve

RNG_SEED = 7
BRUTE = 20001          # dense samples of the brute-force projection
TOL_PROJ = 1e-9        # projected distance may exceed the brute-force minimum by at most this
TOL_ORTH = 1e-7        # Gauss' lemma, relative to the product of the norms (measured ≤ 1.6e-8)
TOL_BACKEND = 1e-12    # compiled C vs CasADi VM




def _spd3():
    return cd.SPD(3)


CASES = {
    "S2": lambda: random_curve(Sphere(), seed=1),
    "SO3": lambda: random_curve(SO3(), seed=2),
    "SE3": lambda: random_curve(SE3(length_scale=0.5), seed=3),
    "R2": lambda: random_curve(Euclidean(2), seed=4),
    "SPD3": lambda: random_curve(_spd3(), scale=0.3, seed=5),
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def case(request):
    curve = CASES[request.param]()
    return request.param, curve, cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)


def near_points(M, curve, n, spread, rng):
    """Points scattered around the curve (tubular neighbourhood)."""
    s = rng.uniform(0, 1, n)
    base = curve(s)
    v = np.stack([M.to_tangent(b, M.random_tangent(b, rng, spread)) for b in base])
    return M.exp(base, v)


def brute_force(M, curve, x):
    s = np.linspace(0, 1, BRUTE)
    G = curve(s)
    d = np.array([M.dist(xi[None], G) for xi in x])  # (n, BRUTE)
    return d.min(axis=1), s[np.argmin(d, axis=1)]


def test_projection_matches_brute_force(case):
    name, curve, ds = case
    M = curve.manifold
    rng = np.random.default_rng(RNG_SEED)
    x = near_points(M, curve, 40, 0.15, rng)
    e = ds.evaluate(x)
    d_ds = M.dist(x, e["pi"])
    d_bf, s_bf = brute_force(M, curve, x)
    on_curve = e["sigma"] >= 0          # points projecting onto the extension are checked below
    # never worse than the dense search (beyond rounding), and never in a worse basin
    assert np.all(d_ds[on_curve] <= d_bf[on_curve] + TOL_PROJ + 1e-4 * (1.0 / BRUTE)), name
    # the extension is only used where it really is closer than the whole curve
    assert np.all(d_ds <= d_bf + TOL_PROJ + 1e-4 / BRUTE)


def test_gauss_lemma_orthogonality(case):
    name, curve, ds = case
    if name == "SE3":
        pytest.skip("SE(3)'s weighted left-invariant metric is not bi-invariant: Gauss' lemma "
                    "holds only approximately in the body-frame algebra (paper section 4-C)")
    M = curve.manifold
    rng = np.random.default_rng(RNG_SEED + 1)
    x = near_points(M, curve, 30, 0.1, rng)
    e = ds.evaluate(x)
    inside = (e["s"] > 1e-3) & (e["s"] < 1 - 1e-3)
    assert inside.sum() >= 10
    vel = curve.velocity(e["s"][inside])
    xi = x[inside]
    prop = M.transport(e["pi"][inside], xi, vel)
    conv = M.log(xi, e["pi"][inside])
    ip = M.inner(xi, prop, conv)
    scale = M.norm(xi, prop) * M.norm(xi, conv) + 1e-300
    assert np.all(np.abs(ip) <= TOL_ORTH * np.maximum(scale, 1e-6)), (name, np.max(np.abs(ip) / scale))


def test_goal_is_equilibrium(case):
    name, curve, ds = case
    f = ds(curve.end_point)
    assert np.all(np.isfinite(f))
    # the grid holds s = 1, where d = 0: the Newton steps start at the minimiser and move by
    # ≈ ε·|γ'|/φ'', clamped at 1; ζ(1) = 0 and log_x x = 0, so f and 1 − s are rounding
    assert np.max(np.abs(f)) < 1e-9
    assert ds.phase(curve.end_point) == pytest.approx(1.0, abs=1e-9)


def test_batch_equals_loop_and_vm(case):
    name, curve, ds = case
    M = curve.manifold
    x = near_points(M, curve, 11, 0.2, np.random.default_rng(3))
    fb = ds(x)
    fl = np.stack([ds(xi) for xi in x])
    np.testing.assert_allclose(fb, fl, rtol=0, atol=1e-14)
    ds_vm = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, compile=False)
    np.testing.assert_allclose(ds_vm(x), fb, rtol=0, atol=TOL_BACKEND)


def test_lyapunov_decreases_and_converges(case):
    name, curve, ds = case
    M = curve.manifold
    rng = np.random.default_rng(RNG_SEED + 2)
    x0 = near_points(M, curve, 6, 0.1, rng)
    dt = 2e-3
    X = ds.rollout(x0, dt, 3000)
    V = np.stack([ds.lyapunov(X[:, k]) for k in range(0, X.shape[1], 10)], axis=1)
    # non-increasing up to the discretisation error of one sampled interval
    assert np.all(np.diff(V, axis=1) <= 1e-6 * (1 + V[:, :-1])), name
    d_end = M.dist(X[:, -1], curve.end_point[None])
    assert np.all(d_end < 1e-2), (name, d_end)


def test_converges_from_random_starts(case):
    name, curve, ds = case
    M = curve.manifold
    rng = np.random.default_rng(RNG_SEED + 3)
    if isinstance(M, (Euclidean, SE3)):
        x0 = M.exp(curve.end_point, np.stack([M.random_tangent(curve.end_point, rng, 1.0) for _ in range(8)]))
    elif isinstance(M, cd.SPD):
        x0 = M.exp(curve.end_point, np.stack([M.random_tangent(curve.end_point, rng, 0.7) for _ in range(8)]))
    else:
        x0 = M.random_point(rng, 8)
    X = ds.rollout(x0, 0.01, 1500)
    d_end = M.dist(X[:, -1], curve.end_point[None])
    assert np.all(np.isfinite(X))
    assert np.all(d_end < 1e-2), (name, d_end)


def test_sphere_cut_locus_is_finite():
    curve = CASES["S2"]()
    ds = cd.CurveDS(curve)
    M = curve.manifold
    pts = np.stack([-curve.end_point, -curve.start_point, -curve(0.5)])
    f = ds(pts)
    assert np.all(np.isfinite(f))
    X = ds.rollout(pts, 0.01, 2000)
    assert np.all(np.isfinite(X))


def test_ties_go_to_largest_phase():
    """A geodesic arc on the equator of S²: the pole is at distance π/2 from every point of it."""
    M = Sphere()
    a = 0.4
    curve = BezierCurve(M, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, a, 0.0]]), np.array([[0.0, 2 * a, 0.0]]))
    ds = cd.CurveDS(curve)
    pole = np.array([0.0, 0.0, 1.0])
    d = M.dist(pole[None], curve(np.linspace(0, 1, 11)))
    np.testing.assert_allclose(d, np.pi / 2, atol=1e-15)   # a true tie along the whole arc
    e = ds.evaluate(pole)
    assert e["s"] == 1.0 and e["sigma"] == 1.0
    assert np.all(np.isfinite(ds(pole)))


def test_points_before_start_use_the_geodesic_extension():
    M = Euclidean(2)
    curve = BezierCurve(M, np.array([[0.0, 0.0]]), np.array([[0.5, 0.0]]), np.array([[1.0, 0.2]]))
    ds = cd.CurveDS(curve)
    v0 = curve.velocity(0.0)
    x = -0.3 * v0 + np.array([0.0, 0.1])         # behind the start, off the extension line
    e = ds.evaluate(x)
    assert e["sigma"] < 0 and e["s"] == 0.0
    # closest point of the straight extension line, computed independently
    t = np.dot(x, v0) / np.dot(v0, v0)
    np.testing.assert_allclose(e["pi"], t * v0, atol=1e-10)
    # propagation along γ'(0) and convergence orthogonal to it (Gauss' lemma on the extension)
    f = ds(x)
    np.testing.assert_allclose(f, v0 + 3.0 * (t * v0 - x), atol=1e-9)


def test_duration_rescales_propagation():
    curve = CASES["R2"]()
    x = curve(0.4) + np.array([0.02, -0.01])
    f1 = cd.CurveDS(curve, k_nc=3.0)(x)
    f2 = cd.CurveDS(curve, k_nc=3.0, duration=2.0)(x)
    conv = 3.0 * (cd.CurveDS(curve).project(x) - x)
    np.testing.assert_allclose(f2 - conv, 0.5 * (f1 - conv), atol=1e-12)


@pytest.mark.parametrize("bad", [dict(k_tc=0.0), dict(k_nc=-1.0), dict(k_g=np.nan), dict(duration=0.0)])
def test_bad_gains_raise(bad):
    with pytest.raises(ValueError):
        cd.CurveDS(CASES["R2"](), **bad)


def test_bad_queries_raise():
    ds = cd.CurveDS(CASES["S2"]())
    with pytest.raises(ValueError, match="non-finite"):
        ds(np.array([np.nan, 0.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        ds(np.zeros(4))
    with pytest.raises(ValueError, match="dt"):
        ds.rollout(np.array([0.0, 0.0, 1.0]), -0.1, 10)
    X = ds.rollout(np.array([0.0, 0.0, 1.0]), 0.01, 7)
    assert X.shape == (8, 3)
    X = ds.rollout(np.tile([0.0, 0.0, 1.0], (3, 1)), 0.01, 30)
    assert X.shape == (3, 31, 3)
