"""Composite quadratic Bézier curves on every manifold (:mod:`cdsm_casadi.curves.curve`).

* Continuity: C⁰ and C¹ at every joint, checked against an independent one-sided finite
  difference of the *evaluated* curve on each side of the joint (neighbours mapped into
  T_{γ(s_joint)} by log); the paper's parallel-transport C¹ form is shown to leave a kink.
* Evaluation: velocity vs a central difference inside segments, numpy vs the symbolic (SX)
  path, batching over any shape of s, clamping, NaN, s = 1, the segment index rule.
* Persistence and validation: JSON round trip (bitwise), from_vector sizes, constructor checks.
* ``symbolic_eval`` with the parameters as a symbol.

Random curves come from ``conftest.random_bezier_curve`` (``chain_segments``; on the sphere
step by step with ``next_segment``); tolerances from ``conftest.CURVE_TOL`` / ``TOL``.
"""
from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

from cdsm_casadi.curves.curve import BezierCurve, symbolic_eval
from cdsm_casadi.geometry.manifolds import SE3, SO3, SPD, Euclidean, Sphere

from conftest import (CURVE_MANIFOLDS, CURVE_TOL, TOL, assert_close, manifold_id,
                      random_bezier_curve, seed_of)

J = 5
curve_manifolds = pytest.mark.parametrize("m", CURVE_MANIFOLDS, ids=manifold_id)

# One-sided 6th-order first-derivative stencil on the nodes 0, h, ..., 6h.  With h = 1e-3 the
# truncation error is h⁶/7 · |f⁽⁷⁾| (≈ 1e-11 relative here: γ's k-th s-derivative grows like
# Jᵏ) and the rounding error about ε · Σ|c| / h ≈ 6e-12 — both far below the 1e-9 asserted,
# and checked in each test by comparing with h/2 (see ``_joint_derivatives``).
FD_ONE_SIDED = np.array([-49 / 20, 6.0, -15 / 2, 20 / 3, -15 / 4, 6 / 5, -1 / 6])
FD_H = 1e-3
# 4th-order central stencil on -2h..2h for the velocity inside segments: truncation
# h⁴/30 · |f⁽⁵⁾| ≈ 2e-12 and rounding ≈ 1.5 ε / h ≈ 1e-12 relative at h = 2e-4.
FD_CENTRAL = np.array([1 / 12, -2 / 3, 0.0, 2 / 3, -1 / 12])
FD_CENTRAL_H = 2e-4


@pytest.fixture(scope="module")
def curves():
    """``get(m, c1="dexp") -> BezierCurve``: one seeded random curve per (manifold, c1)."""
    cache = {}

    def get(m, c1="dexp"):
        if (m, c1) not in cache:
            rng = np.random.default_rng(seed_of("curve", m.name, c1))
            cache[m, c1] = random_bezier_curve(m, J, rng, size=0.3, c1=c1)
        return cache[m, c1]

    return get


def _vnorm(v) -> float:
    return float(np.linalg.norm(np.asarray(v).ravel()))


def _log_at(m, x0, pts):
    return m.log(np.broadcast_to(x0, pts.shape), pts)


def _one_sided(curve, s0, h, side):
    """d/ds of log_{γ(s0)} γ(s0 + side·k·h) at k = 0, from the nodes on one side only."""
    m = curve.manifold
    x0 = curve(s0)
    u = _log_at(m, x0, curve(s0 + side * h * np.arange(FD_ONE_SIDED.size)))
    return side * np.tensordot(FD_ONE_SIDED, u, axes=1) / h


def _joint_derivatives(curve, s0, h=FD_H):
    """(left, right, velocity(s0), |v|) at the joint s0, after the FD self-check at h/2."""
    v = curve.velocity(s0)
    vn = _vnorm(v)
    out = []
    for side in (-1, 1):
        d, d_half = _one_sided(curve, s0, h, side), _one_sided(curve, s0, h / 2, side)
        # D(h) − D(h/2) ≈ (1 − 2⁻⁶) · truncation(h): the stencil is accurate at this h.
        # (The right side is log∘exp of a quadratic, which the stencil differentiates exactly;
        # the left side, exp on segment j − 1 read through log at p_j, is the real test.)
        assert _vnorm(d - d_half) / vn < CURVE_TOL["fd_trunc"], \
            f"FD stencil not converged at s={s0} (side {side}): {_vnorm(d - d_half) / vn:.3g}"
        out.append(d)
    return out[0], out[1], v, vn


# -- continuity -----------------------------------------------------------------------------------
@curve_manifolds
def test_c0_at_joints(m, curves):
    curve = curves(m)
    for j in range(1, J):
        s0 = j / J
        # just left of the joint is evaluated on segment j − 1 (t → 1), at it on segment j (t = 0)
        left, right = curve(s0 - 1e-12), curve(s0)
        assert float(m.dist(left, right)) < CURVE_TOL["joint"], f"{m.name}: C⁰ broken at joint {j}"
        assert_close(right, curve.base_points[j], TOL["batch"], f"{m.name}: γ({j}/J) = p_{j}")


@curve_manifolds
def test_c1_at_joints_by_finite_differences(m, curves):
    curve = curves(m)
    for j in range(1, J):
        left, right, v, vn = _joint_derivatives(curve, j / J)
        tol = CURVE_TOL["joint"]
        assert _vnorm(left - right) / vn < tol, \
            f"{m.name}: C¹ jump {_vnorm(left - right) / vn:.3g} at joint {j}"
        assert _vnorm(left - v) / vn < tol, f"{m.name}: left FD vs velocity at joint {j}"
        assert _vnorm(right - v) / vn < tol, f"{m.name}: right FD vs velocity at joint {j}"


@pytest.mark.parametrize("m", [Sphere(), SO3(), SE3(length_scale=0.1), SPD(2), SPD(3)],
                         ids=manifold_id)
def test_transport_c1_leaves_a_kink(m, curves):
    """The paper's PT form of C¹ is not C¹ on curved spaces (so the test above can fail).

    Measured jumps ‖γ'(s⁻) − γ'(s⁺)‖ / ‖γ'‖ here: 6e-2 (S²), 0.25 (SO(3)), 0.42 (SE(3)),
    4e-2 / 9e-3 (SPD(2) / SPD(3)), against ≤ 5e-12 for ``c1="dexp"``.
    """
    curve = curves(m, "transport")
    jumps = []
    for j in range(1, J):
        s0 = j / J
        assert float(m.dist(curve(s0 - 1e-12), curve(s0))) < CURVE_TOL["joint"]  # still C⁰
        left, right, v, vn = _joint_derivatives(curve, s0)
        assert _vnorm(right - v) / vn < CURVE_TOL["joint"]   # velocity is the right derivative
        jumps.append(_vnorm(left - right) / vn)
    assert max(jumps) > CURVE_TOL["kink"], f"{m.name}: no kink with c1='transport': {jumps}"


def test_transport_and_dexp_agree_on_flat_space():
    m = Euclidean(2)
    a, b = (random_bezier_curve(m, J, np.random.default_rng(3), c1=c1) for c1 in ("dexp", "transport"))
    assert_close(a.to_vector(), b.to_vector(), TOL["batch"], "ℝ²: dexp vs transport chain")


# -- evaluation ---------------------------------------------------------------------------------
@curve_manifolds
def test_velocity_matches_central_difference(m, curves):
    curve = curves(m)
    h, k = FD_CENTRAL_H, np.arange(-2, 3)
    t = np.array([0.05, 0.3, 0.5, 0.77, 0.95])
    for s in ((np.arange(J)[:, None] + t) / J).ravel():
        x0 = curve(s)
        u = _log_at(m, x0, curve(s + h * k))
        fd = np.tensordot(FD_CENTRAL, u, axes=1) / h
        v = curve.velocity(s)
        assert _vnorm(fd - v) / _vnorm(v) < CURVE_TOL["fd_central"], f"{m.name} at s={s}"


def _sx_function(curve):
    s = ca.SX.sym("s")
    x, v = curve.symbolic(s)
    return ca.Function("gamma", [s], [x, v])


def _phases():
    joints = np.arange(J + 1) / J
    inner = np.random.default_rng(7).uniform(0, 1, 25)
    return np.concatenate([joints, joints[1:-1] - 1e-9, inner, [-0.3, 1.4]])


@curve_manifolds
def test_numpy_matches_symbolic(m, curves):
    curve = curves(m)
    f = _sx_function(curve)
    for s in _phases():
        xs, vs = (np.array(o).reshape(m.point_shape if i == 0 else m.tangent_shape, order="F")
                  for i, o in enumerate(f(s)))
        assert_close(xs, curve(s), TOL["backend"], f"{m.name} γ({s}) SX vs numpy")
        assert_close(vs, curve.velocity(s), TOL["backend"], f"{m.name} γ'({s}) SX vs numpy")
    # calling the curve with a CasADi phase gives the same expression
    sym = ca.SX.sym("s")
    g = ca.Function("g", [sym], [curve(sym), curve.velocity(sym)])
    for a, b in zip(g(0.37), f(0.37)):
        assert np.array_equal(np.array(a), np.array(b))


@curve_manifolds
@pytest.mark.parametrize("shape", [(7,), (3, 4)], ids=str)
def test_vectorised_over_s(m, curves, shape):
    curve = curves(m)
    s = np.random.default_rng(seed_of("vec", m.name, shape)).uniform(-0.1, 1.1, size=shape)
    x, v = curve(s), curve.velocity(s)
    assert x.shape == shape + tuple(m.point_shape)
    assert v.shape == shape + tuple(m.tangent_shape)
    for idx in np.ndindex(*shape):
        assert_close(x[idx], curve(s[idx]), TOL["batch"], f"{m.name} γ batched at {idx}")
        assert_close(v[idx], curve.velocity(s[idx]), TOL["batch"], f"{m.name} γ' batched at {idx}")
    assert curve(0.5).shape == tuple(m.point_shape)
    assert curve.velocity(np.float64(0.5)).shape == tuple(m.tangent_shape)


@curve_manifolds
def test_clamping_nan_and_end_point(m, curves):
    curve = curves(m)
    for outside, inside in ((-0.5, 0.0), (-1e-300, 0.0), (1.0 + 1e-12, 1.0), (7.0, 1.0)):
        assert np.array_equal(curve(outside), curve(inside)), f"{m.name}: s={outside} not clamped"
        assert np.array_equal(curve.velocity(outside), curve.velocity(inside))
    assert np.array_equal(curve(np.array([-2.0, 3.0])), curve(np.array([0.0, 1.0])))
    assert_close(curve(1.0), curve.end_point, TOL["batch"], f"{m.name}: γ(1) = end_point")
    assert_close(curve(1.0), m.exp(curve.base_points[-1], curve.w3[-1]), TOL["batch"])
    assert_close(curve(0.0), curve.start_point, TOL["batch"])
    for bad in (np.nan, np.array([0.2, np.nan]), np.inf, -np.inf):
        with pytest.raises(ValueError, match="non-finite"):
            curve(bad)
        with pytest.raises(ValueError, match="non-finite"):
            curve.velocity(bad)


@curve_manifolds
def test_segment_index_rule(m, curves):
    """j = min(⌊sJ⌋, J − 1), t = sJ − j: γ(s) = exp_{p_j}(2(1 − t)t w₂ⱼ + t² w₃ⱼ)."""
    curve = curves(m)
    s = np.concatenate([np.arange(J + 1) / J, np.linspace(0, 1, 23), [1 - 1e-15, 1e-15]])
    for si in s:
        j = min(int(np.floor(si * J)), J - 1)
        t = si * J - j
        p, w2, w3 = curve.segments[j]
        want = m.exp(p, 2 * (1 - t) * t * w2 + t * t * w3)
        assert_close(curve(si), want, TOL["batch"], f"{m.name}: γ({si}) not on segment {j}")
    # at a joint the velocity is the right derivative: dγ/ds(j/J) = 2J w₂ⱼ (tangent at p_j)
    for j in range(J):
        assert_close(curve.velocity(j / J), 2 * J * curve.w2[j], TOL["identity"],
                     f"{m.name}: velocity at the start of segment {j}")
    # s = 1 belongs to the last segment (t = 1), not to a segment J
    p, w2, w3 = curve.segments[-1]
    assert_close(curve.velocity(1.0), 2 * J * m.dexp(p, w3, w3 - w2), TOL["identity"],
                 f"{m.name}: velocity at s = 1")


# -- persistence and validation ---------------------------------------------------------------------
@pytest.mark.parametrize("m", CURVE_MANIFOLDS + (SE3(length_scale=0.37), Euclidean(5), Sphere(3)),
                         ids=manifold_id)
def test_json_round_trip_is_exact(m, tmp_path):
    curve = random_bezier_curve(m, 4, np.random.default_rng(seed_of("json", m.name)))
    path = curve.save(tmp_path / "curve.json")
    back = BezierCurve.load(path)
    assert back.manifold == m and type(back.manifold) is type(m)
    assert back.n_segments == curve.n_segments
    assert np.array_equal(back.to_vector(), curve.to_vector())   # bitwise
    assert np.array_equal(back.base_points, curve.base_points)
    assert np.array_equal(back.w2, curve.w2) and np.array_equal(back.w3, curve.w3)
    d = json.loads(path.read_text())
    assert d["format"] == "cdsm-bezier-curve" and len(d["params"]) == BezierCurve.param_size(m, 4)
    # to_vector / from_vector is the identity as well
    again = BezierCurve.from_vector(m, 4, curve.to_vector())
    assert np.array_equal(again.w3, curve.w3) and np.array_equal(again.base_points, curve.base_points)


def test_load_rejects_foreign_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"params": [1.0]}))
    with pytest.raises(ValueError, match="format"):
        BezierCurve.load(p)
    d = random_bezier_curve(Sphere(), 2, np.random.default_rng(0)).to_dict()
    d["manifold"] = {"type": "Torus"}
    with pytest.raises(ValueError, match="unknown manifold"):
        BezierCurve.from_dict(d)


@curve_manifolds
def test_from_vector_wrong_size(m, curves):
    vec = curves(m).to_vector()
    for bad in (vec[:-1], np.append(vec, 0.0)):
        with pytest.raises(ValueError, match="expected"):
            BezierCurve.from_vector(m, J, bad)
    with pytest.raises(ValueError):
        BezierCurve.from_vector(m, J + 1, vec)


@curve_manifolds
def test_constructor_rejects_bad_input(m, curves):
    c = curves(m)
    bp, w2, w3 = c.base_points, c.w2, c.w3
    bad_shapes = [
        (bp[0], w2, w3),                   # no segment axis
        (bp[:, :-1], w2, w3),              # wrong point shape
        (bp, w2[:-1], w3),                 # w2 for fewer segments
        (bp, w2, w3[..., :-1]),            # wrong tangent shape
        (bp[:0], w2[:0], w3[:0]),          # J = 0
    ]
    for args in bad_shapes:
        with pytest.raises(ValueError):
            BezierCurve(m, *args)
    for which in range(3):
        args = [np.array(bp), np.array(w2), np.array(w3)]
        args[which].flat[1] = np.nan
        with pytest.raises(ValueError):
            BezierCurve(m, *args)


@pytest.mark.parametrize("m, off", [
    (Sphere(), lambda bp: bp * 1.01),
    (SO3(), lambda bp: bp * np.array([1.0, 1.0, 1.0, 1.1])),
    (SE3(0.1), lambda bp: np.concatenate([2 * bp[:, :4], bp[:, 4:]], axis=1)),
    (SPD(2), lambda bp: bp - 10 * np.eye(2)),                           # not positive definite
    (SPD(3), lambda bp: bp + np.triu(np.ones((3, 3)), 1)),              # not symmetric
], ids=["Sphere", "SO3", "SE3", "SPD2-indefinite", "SPD3-asymmetric"])
def test_constructor_rejects_off_manifold_base_points(m, off, curves):
    c = curves(m)
    with pytest.raises(ValueError, match=m.name.split("(")[0]):
        BezierCurve(m, off(c.base_points), c.w2, c.w3)


# -- symbolic parameters --------------------------------------------------------------------------
@curve_manifolds
def test_symbolic_eval_with_symbolic_params(m, curves):
    curve = curves(m)
    s = ca.SX.sym("s")
    P = ca.SX.sym("P", BezierCurve.param_size(m, J))
    f = ca.Function("gamma_p", [s, P], list(symbolic_eval(m, J, s, P)))
    vec = curve.to_vector()
    for si in _phases():
        x, v = f(si, vec)
        assert_close(np.array(x).reshape(m.point_shape, order="F"), curve(si), TOL["backend"],
                     f"{m.name}: symbolic params γ({si})")
        assert_close(np.array(v).reshape(m.tangent_shape, order="F"), curve.velocity(si),
                     TOL["backend"], f"{m.name}: symbolic params γ'({si})")
    # a different parameter vector gives that curve: the numbers are not baked in
    other = random_bezier_curve(m, J, np.random.default_rng(seed_of("other", m.name)))
    x, _ = f(0.61, other.to_vector())
    assert_close(np.array(x).reshape(m.point_shape, order="F"), other(0.61), TOL["backend"])
