"""Property tests of every manifold, written once, on the numpy path and the CasADi SX path.

Properties: exp∘log, log∘exp, dist = ‖log‖, symmetry, transport an isometry into T_y with
transport_{x→y}(log_x y) = −log_y x, at generic points, near zero, at y = x and near the cut
locus. Then batching, independent oracles (scipy Rotation, 4×4 matrices and expm, great-circle
formulas), derivatives against finite differences, a NaN regression at zero and input
validation. Samplers, the SX wrappers and all tolerances live in ``conftest.py``.
"""
from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from cdsm_casadi import SE3, SO3, Euclidean, Sphere
from cdsm_casadi.symbolic.projection import ManifoldProjection, SphereProjection, projection_for, register_projection

from conftest import (CODEGEN_MAPS, KINDS, MAP_ARGS, TOL, Evaluator, arg_shape, assert_close,
                      has_cut_locus, sample, seed_of, special_point,
                      tangent_with_rot_norm, to_dm, tol_for, vec_f)

kinds = pytest.mark.parametrize("kind", KINDS)


# -- numpy path == SX path ----------------------------------------------------------------------
@kinds
@pytest.mark.parametrize("name", CODEGEN_MAPS + ("inner",))
def test_numpy_matches_sx(manifold, sx_registry, kind, name):
    s = sample(manifold, kind)
    sx = sx_registry(manifold)
    args = {"exp": (s.x, s.v), "log": (s.x, s.y), "dist": (s.x, s.y), "sq_dist": (s.x, s.y),
            "transport": (s.x, s.y, s.w), "inner": (s.x, s.v, s.w)}[name]
    got = sx.call(name, *args)
    want = getattr(manifold, name)(*args)
    assert_close(got, want, TOL["backend"], f"{manifold.name} {name} SX vs numpy ({kind})")


# -- the Riemannian identities --------------------------------------------------------------
@kinds
def test_exp_log_roundtrip(ev, kind):
    m = ev.m
    s = sample(m, kind)
    y2 = ev.exp(s.x, ev.log(s.x, s.y))
    # Lie groups: q and −q are the same rotation, so compare through the distance.
    assert_close(ev.dist(y2, s.y), np.zeros(len(s.x)), tol_for(kind), f"{ev} dist(exp(log), y)")
    if not m.is_lie_group:
        assert_close(y2, s.y, tol_for(kind), f"{ev} exp(x, log(x, y))")


@kinds
def test_log_exp_roundtrip(ev, kind):
    s = sample(ev.m, kind)
    assert_close(ev.log(s.x, ev.exp(s.x, s.v)), s.v, tol_for(kind), f"{ev} log(x, exp(x, v))")


@kinds
def test_dist_is_norm_of_log(ev, kind):
    s = sample(ev.m, kind)
    lg = ev.log(s.x, s.y)
    d = ev.dist(s.x, s.y)
    assert_close(d, ev.norm(s.x, lg), tol_for(kind), f"{ev} dist vs ‖log‖")
    assert_close(ev.sq_dist(s.x, s.y), d ** 2, tol_for(kind), f"{ev} sq_dist vs dist²")
    assert np.all(d >= 0)
    if kind == "equal":
        assert_close(d, np.zeros_like(d), TOL["equal_dist"], f"{ev} dist(x, x)", rel=False)


@kinds
def test_dist_symmetric(ev, kind):
    s = sample(ev.m, kind)
    assert_close(ev.dist(s.x, s.y), ev.dist(s.y, s.x), tol_for(kind), f"{ev} dist symmetry")
    assert_close(ev.sq_dist(s.x, s.y), ev.sq_dist(s.y, s.x), tol_for(kind),
                 f"{ev} sq_dist symmetry")


# Regression: Sphere.transport once used 1 + x·y, which cancels near the antipode (isometry
# error 5.8e-9 at π − θ = 1e-3); it now uses ½‖x + y‖² and projects v onto T_x first, so the
# near-cut samples below meet the same 1e-10 tolerance as the other manifolds.


@kinds
def test_transport_isometry_into_tangent_space(ev, kind):
    m = ev.m
    s = sample(m, kind)
    tv = ev.transport(s.x, s.y, s.v)
    tw = ev.transport(s.x, s.y, s.w)
    tol = tol_for(kind)
    assert_close(ev.inner(s.y, tv, tw), ev.inner(s.x, s.v, s.w), tol, f"{ev} ⟨Pv, Pw⟩_y")
    assert_close(ev.inner(s.y, tw, tw), ev.inner(s.x, s.w, s.w), tol, f"{ev} ‖Pw‖_y")
    assert_close(ev.to_tangent(s.y, tw), tw, tol, f"{ev} transport lands in T_y")
    if isinstance(m, Sphere):
        assert_close(np.sum(s.y * tw, axis=-1), np.zeros(len(s.y)), tol, f"{ev} y·Pw", rel=False)
    if kind == "equal":
        assert_close(tw, s.w, TOL["identity"], f"{ev} transport x → x is the identity")


@kinds
def test_transport_of_log(ev, kind):
    s = sample(ev.m, kind)
    got = ev.transport(s.x, s.y, ev.log(s.x, s.y))
    assert_close(got, -ev.log(s.y, s.x), tol_for(kind), f"{ev} P(log_x y) = −log_y x")


@kinds
def test_lie_double_cover_and_shortest_rotation(lie_ev, kind):
    """log takes the shortest rotation: ‖ω‖ ≤ π and log(x, y) = log(x, y with −q)."""
    ev = lie_ev
    s = sample(ev.m, kind)
    lg = ev.log(s.x, s.y)
    assert np.all(np.linalg.norm(lg[:, :3], axis=-1) <= np.pi + 1e-12)
    y_neg = np.array(s.y)
    y_neg[:, :4] *= -1
    assert_close(ev.log(s.x, y_neg), lg, tol_for(kind), f"{ev} log(x, −q) = log(x, q)")
    assert_close(ev.dist(s.x, y_neg), ev.dist(s.x, s.y), tol_for(kind), f"{ev} dist double cover")


# -- batching -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", CODEGEN_MAPS + ("inner", "norm", "to_tangent"))
def test_batched_matches_loop(manifold, name):
    m = manifold
    s = sample(m, "generic")
    args = {"exp": (s.x, s.v), "log": (s.x, s.y), "dist": (s.x, s.y), "sq_dist": (s.x, s.y),
            "transport": (s.x, s.y, s.w), "inner": (s.x, s.v, s.w), "norm": (s.x, s.v),
            "to_tangent": (s.x, s.w)}[name]
    f = getattr(m, name)
    batched = np.asarray(f(*args))
    looped = np.stack([np.asarray(f(*[a[i] for a in args])) for i in range(len(s.x))])
    assert_close(batched, looped, TOL["batch"], f"{m.name} {name} batched vs loop")


# -- independent oracles: SO(3) vs scipy Rotation --------------------------------------------
def _xyzw(q):
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _wxyz(q):
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _same_sign(q, ref):
    """q with the sign of ref (q and −q are one rotation)."""
    return q * np.where(np.sum(q * ref, axis=-1, keepdims=True) < 0, -1.0, 1.0)


# rotation angles on both sides of every Taylor switch (θ² = 1e-2, (θ/2)² = 1e-2) and near π
ANGLES = np.array([0.0, 1e-9, 1e-4, 0.05, 0.0999, 0.1001, 0.1999, 0.2001, 0.5, 1.0, 2.0, 3.0,
                   np.pi - 1e-3])


def _so3_data():
    m = SO3()
    n = len(ANGLES)
    rng = np.random.default_rng(seed_of("so3-oracle"))
    x, y = m.random_point(rng, n), m.random_point(rng, n)
    w = tangent_with_rot_norm(m, x, rng, ANGLES)
    p = rng.normal(size=(n, 3))
    return m, x, y, w, p


def test_so3_vs_scipy(path_kind, sx_registry):
    m, x, y, w, p = _so3_data()
    ev = Evaluator(m, path_kind, sx_registry(m))
    rx, ry = Rotation.from_quat(_xyzw(x)), Rotation.from_quat(_xyzw(y))
    tol = TOL["oracle"]

    want = _wxyz(Rotation.from_rotvec(w).as_quat())
    got = ev.group_exp(w)
    assert_close(_same_sign(got, want), want, tol, f"{ev} Exp vs from_rotvec")

    want = _wxyz((rx * Rotation.from_rotvec(w)).as_quat())
    got = ev.exp(x, w)
    assert_close(_same_sign(got, want), want, tol, f"{ev} exp(x, ω) vs Rx·R(ω)")

    assert_close(ev.log(x, y), (rx.inv() * ry).as_rotvec(), tol, f"{ev} log vs as_rotvec")
    assert_close(ev.group_log(x), rx.as_rotvec(), tol, f"{ev} Log vs as_rotvec")

    want = _wxyz((rx * ry).as_quat())
    assert_close(_same_sign(ev.compose(x, y), want), want, tol, f"{ev} compose vs Rx·Ry")
    want = _wxyz(rx.inv().as_quat())
    assert_close(_same_sign(ev.inverse(x), want), want, tol, f"{ev} inverse vs Rx⁻¹")
    assert_close(ev.act(x, p), rx.apply(p), tol, f"{ev} act vs apply")
    assert_close(ev.to_matrix(x), rx.as_matrix(), tol, f"{ev} to_matrix vs as_matrix")
    assert_close(ev.dist(x, y), (rx.inv() * ry).magnitude(), tol, f"{ev} dist vs magnitude")
    # the double cover: −q is the same rotation
    assert_close(ev.dist(x, -x), np.zeros(len(x)), tol, f"{ev} dist(q, −q)", rel=False)
    assert_close(ev.log(x, -y), ev.log(x, y), tol, f"{ev} log(x, −y) = log(x, y)")


# -- SE(3) vs homogeneous matrices and expm --------------------------------------------------
def _hat(xi):
    """4×4 twist matrix [[ŵ, v], [0, 0]] of a body twist (ω, v)."""
    w, v = xi[:3], xi[3:]
    t = np.zeros((4, 4))
    t[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    t[:3, 3] = v
    return t


def _vee(t):
    return np.array([t[2, 1], t[0, 2], t[1, 0], t[0, 3], t[1, 3], t[2, 3]])


@pytest.mark.parametrize("length_scale", [0.1, 1.0])
def test_se3_vs_homogeneous_matrices(path_kind, sx_registry, length_scale):
    m = SE3(length_scale=length_scale)
    ev = Evaluator(m, path_kind, sx_registry(m))
    rng = np.random.default_rng(seed_of("se3-oracle", length_scale))
    n = len(ANGLES)
    x, y = m.random_point(rng, n), m.random_point(rng, n)
    xi = tangent_with_rot_norm(m, x, rng, ANGLES)
    p = rng.normal(size=(n, 3))
    tx, ty = m.to_matrix(x), m.to_matrix(y)
    tol = TOL["oracle"]
    assert_close(m.to_matrix(ev.compose(x, y)), tx @ ty, tol, f"{ev} compose vs Tx Ty")
    assert_close(m.to_matrix(ev.inverse(x)), np.linalg.inv(tx), tol, f"{ev} inverse vs Tx⁻¹")
    ph = np.concatenate([p, np.ones((n, 1))], axis=1)
    assert_close(ev.act(x, p), np.einsum("bij,bj->bi", tx, ph)[:, :3], tol, f"{ev} act vs Tx p")
    want = np.stack([tx[i] @ scipy.linalg.expm(_hat(xi[i])) for i in range(n)])
    assert_close(m.to_matrix(ev.exp(x, xi)), want, tol, f"{ev} exp vs Tx expm(ξ^)")
    assert_close(m.to_matrix(ev.group_exp(xi)), np.stack([scipy.linalg.expm(_hat(e)) for e in xi]),
                 tol, f"{ev} Exp vs expm")
    rel = np.linalg.inv(tx) @ ty
    want = np.stack([_vee(np.real(scipy.linalg.logm(r))) for r in rel])
    assert_close(ev.log(x, y), want, 1e-8, f"{ev} log vs logm(Tx⁻¹ Ty)")
    d2 = length_scale ** 2 * np.sum(want[:, :3] ** 2, -1) + np.sum(want[:, 3:] ** 2, -1)
    assert_close(ev.sq_dist(x, y), d2, 1e-8, f"{ev} sq_dist vs screw distance of logm")


# -- spheres vs great-circle formulas ----------------------------------------------------------
@pytest.mark.parametrize("n", [2, 3])
def test_sphere_vs_great_circles(path_kind, sx_registry, n):
    m = Sphere(n)
    ev = Evaluator(m, path_kind, sx_registry(m))
    rng = np.random.default_rng(seed_of("sphere-oracle", n))
    k = len(ANGLES) - 1
    x, y = m.random_point(rng, k), m.random_point(rng, k)
    v = tangent_with_rot_norm(m, x, rng, ANGLES[1:])
    tol = TOL["oracle"]
    th = np.linalg.norm(v, axis=-1, keepdims=True)
    want = np.cos(th) * x + np.sin(th) * v / th
    assert_close(ev.exp(x, v), want, tol, f"{ev} exp vs cos θ x + sin θ v̂")
    if n == 2:  # Rodrigues: rotate x about k = x × v̂ by θ
        kax = np.cross(x, v / th)
        rod = (x * np.cos(th) + np.cross(kax, x) * np.sin(th)
               + kax * np.sum(kax * x, -1, keepdims=True) * (1 - np.cos(th)))
        assert_close(ev.exp(x, v), rod, tol, f"{ev} exp vs Rodrigues")
    c = np.clip(np.sum(x * y, -1, keepdims=True), -1, 1)
    ang = np.arccos(c)
    u = y - c * x
    assert_close(ev.log(x, y), ang * u / np.linalg.norm(u, axis=-1, keepdims=True), 1e-9,
                 f"{ev} log vs arccos formula")
    assert_close(ev.dist(x, y), ang[:, 0], 1e-9, f"{ev} dist vs arccos(x·y)")


def test_euclidean_maps_are_flat(path_kind, sx_registry):
    m = Euclidean(3)
    ev = Evaluator(m, path_kind, sx_registry(m))
    rng = np.random.default_rng(seed_of("euclid-oracle"))
    x, y, v = rng.normal(size=(3, 5, 3))
    assert_close(ev.exp(x, v), x + v, 1e-15, f"{ev} exp")
    assert_close(ev.log(x, y), y - x, 1e-15, f"{ev} log")
    assert_close(ev.dist(x, y), np.linalg.norm(y - x, axis=-1), 1e-15, f"{ev} dist")
    assert_close(ev.transport(x, y, v), v, 1e-15, f"{ev} transport")


# -- derivatives vs finite differences ----------------------------------------------------------
def _directions(m, kind, x):
    """Directions to differentiate along: tangent basis, or ambient (symmetric) point basis."""
    if kind == "tangent":
        return list(np.asarray(m.tangent_basis(x)))
    shape = arg_shape(m, kind)
    if len(shape) == 2:  # symmetric perturbations keep a symmetric matrix symmetric
        n = shape[0]
        out = []
        for i in range(n):
            for j in range(i, n):
                e = np.zeros((n, n))
                e[i, j] = e[j, i] = 1.0
                out.append(e)
        return out
    return list(np.eye(shape[0]))


JAC_CASES = [("exp", 1), ("log", 1), ("sq_dist", 1), ("transport", 1), ("transport", 2)]


def _points_for(m, at, count=3):
    """[(x, y, v, w)] single points: generic, or at v = 0 / y = x (plus the identity)."""
    s = sample(m, "generic" if at == "generic" else "equal")
    pts = [(s.x[i], s.y[i], s.v[i], s.w[i]) for i in range(count)]
    if at == "zero":
        x0 = special_point(m)
        pts.append((x0, x0.copy(), np.zeros(m.tangent_shape), _directions(m, "tangent", x0)[0]))
    return pts


def _args(name, x, y, v, w):
    return {"exp": (x, v), "log": (x, y), "sq_dist": (x, y), "dist": (x, y),
            "transport": (x, y, w)}[name]


@pytest.mark.parametrize("at", ["generic", "zero"])
@pytest.mark.parametrize("name,wrt", JAC_CASES, ids=[f"{n}-d{w}" for n, w in JAC_CASES])
def test_jacobian_vs_finite_differences(manifold, sx_registry, name, wrt, at):
    m = manifold
    sx = sx_registry(m)
    jac = sx.jacobian(name, wrt)
    shapes = sx.shapes(name)
    f = getattr(m, name)
    h = TOL["fd_step"]
    for x, y, v, w in _points_for(m, at):
        args = list(_args(name, x, y, v, w))
        J = np.array(jac(*[to_dm(a, s) for a, s in zip(args, shapes)]))
        assert np.all(np.isfinite(J)), f"{m.name} d{name}/d{'xyv'[wrt]} not finite at {at}"
        for d in _directions(m, MAP_ARGS[name][wrt], x):
            ap, am = list(args), list(args)
            ap[wrt] = args[wrt] + h * d
            am[wrt] = args[wrt] - h * d
            fd = (np.asarray(f(*ap)) - np.asarray(f(*am))) / (2 * h)
            assert_close(J @ vec_f(d), vec_f(fd), TOL["fd_rel"],
                         f"{m.name} d{name}/d arg{wrt} at {at}, direction\n{d}")


def _sumsq(e):
    return ca.sumsqr(e)


def _fd_hessian(f, a, dirs, h):
    """Matrix of second directional differences dᵢᵀ ∇²f dⱼ of a scalar numpy function."""
    k = len(dirs)
    out = np.zeros((k, k))
    for i in range(k):
        for j in range(i, k):
            di, dj = h * dirs[i], h * dirs[j]
            val = (f(a + di + dj) - f(a + di - dj) - f(a - di + dj) + f(a - di - dj)) / (4 * h * h)
            out[i, j] = out[j, i] = val
    return out


def test_no_nan_at_zero(manifold, sx_registry):
    """Regression: values, gradients and Hessians stay finite (and right) at y = x and v = 0."""
    m = manifold
    sx = sx_registry(m)
    s = sample(m, "equal", n=2)
    x0 = special_point(m)
    for x in [x0, s.x[0], s.x[1]]:
        v0 = np.zeros(m.tangent_shape)
        w = np.asarray(m.tangent_basis(x))[0]
        vals = {"exp": (x, v0), "log": (x, x), "dist": (x, x), "sq_dist": (x, x),
                "transport": (x, x, w), "inner": (x, w, w)}
        for name, args in vals.items():
            shapes = sx.shapes(name)
            dm = [to_dm(a, sh) for a, sh in zip(args, shapes)]
            out = np.array(sx.function(name)(*dm))
            assert np.all(np.isfinite(out)), f"{m.name} {name} value not finite at zero"
            if name == "dist":  # √ at 0: its derivative is undefined by design (use sq_dist)
                continue
            for wrt in range(len(args)):
                J = np.array(sx.jacobian(name, wrt)(*dm))
                assert np.all(np.isfinite(J)), f"{m.name} d{name}/d arg{wrt} not finite at zero"
        # Hessian of sq_dist w.r.t. y at y = x, checked against second differences.
        dm = [to_dm(x, m.point_shape), to_dm(x, m.point_shape)]
        val, g, H = (np.array(o) for o in sx.hessian("sq_dist", 1)(*dm))
        assert np.all(np.isfinite(H)) and np.all(np.isfinite(g)), f"{m.name} ∇² sq_dist NaN"
        assert_close(g.ravel(), np.zeros(g.size), 1e-12, f"{m.name} ∇ sq_dist at y = x", rel=False)
        dirs = _directions(m, "point", x)
        D = np.stack([vec_f(d) for d in dirs], axis=1)
        fd = _fd_hessian(lambda yy: float(m.sq_dist(x, yy)), x, dirs, TOL["fd2_step"])
        assert_close(D.T @ H @ D, fd, 1e-5, f"{m.name} ∇² sq_dist at y = x vs second differences")
        # Hessian of ‖exp(x, v)‖² (point coordinates) w.r.t. v at v = 0.
        dm = [to_dm(x, m.point_shape), to_dm(v0, m.tangent_shape)]
        val, g, H = (np.array(o) for o in sx.hessian("exp", 1, _sumsq)(*dm))
        assert np.all(np.isfinite(H)) and np.all(np.isfinite(g)), f"{m.name} ∇² ‖exp‖² NaN"
        dirs = _directions(m, "tangent", x)
        D = np.stack([vec_f(d) for d in dirs], axis=1)
        fd = _fd_hessian(lambda vv: float(np.sum(np.asarray(m.exp(x, vv)) ** 2)), v0, dirs,
                         TOL["fd2_step"])
        assert_close(D.T @ H @ D, fd, 1e-5, f"{m.name} ∇² ‖exp(x, v)‖² at v = 0 vs differences")


# -- input validation ---------------------------------------------------------------------------
def test_check_point_rejects_bad_input(manifold):
    m = manifold
    rng = np.random.default_rng(seed_of(m.name, "check"))
    good = m.random_point(rng)
    np.testing.assert_array_equal(m.check_point(good), good)
    name = m.name
    bad_shape = np.zeros(tuple(d + 1 for d in m.point_shape))
    with pytest.raises(ValueError, match=_escape(name)):
        m.check_point(bad_shape)
    with pytest.raises(ValueError, match=_escape(name)):
        m.check_point(good.ravel()[:-1])
    nan = np.array(good)
    nan.flat[0] = np.nan
    with pytest.raises(ValueError, match=_escape(name)):
        m.check_point(nan)
    inf = np.array(good)
    inf.flat[-1] = np.inf
    with pytest.raises(ValueError, match=_escape(name)):
        m.check_point(inf)


def _escape(s):
    return re.escape(s)


@pytest.mark.parametrize("m", [Sphere(), Sphere(3), SO3(), SE3(0.1)], ids=lambda m: m.name)
def test_check_point_rejects_non_unit(m):
    rng = np.random.default_rng(seed_of(m.name, "unit"))
    good = m.random_point(rng, size=3)
    m.check_point(good)
    bad = np.array(good)
    k = m.point_shape[0] if isinstance(m, Sphere) else 4
    bad[1, :k] *= 1.01
    with pytest.raises(ValueError, match=_escape(m.name)):
        m.check_point(bad)
    with pytest.raises(ValueError, match=_escape(m.name)):
        m.check_point(bad[1])
    if not isinstance(m, Sphere):
        with pytest.raises(ValueError, match="quaternion"):
            m.check_point(bad[1])


def test_manifold_list_includes_spd_when_present():
    import cdsm_casadi
    from conftest import manifolds
    names = [m.name for m in manifolds()]
    assert len(names) == len(set(names))
    assert ("SPD" in " ".join(names)) == hasattr(cdsm_casadi, "SPD")
    assert all(has_cut_locus(m) == isinstance(m, (Sphere, SO3, SE3)) for m in manifolds())


# -- proximity metrics (the warm rollout's bounded global check relies on them) -----------------
def _chordal_rot(q, r):
    return min(np.linalg.norm(q - r), np.linalg.norm(q + r))


def _stein(X, Y):
    ld = lambda A: np.linalg.slogdet(A)[1]  # noqa: E731
    return ld(0.5 * (X + Y)) - 0.5 * (ld(X) + ld(Y))


def _metric_cases():
    from cdsm_casadi import SPD
    L = 0.3
    return [
        (Sphere(), lambda x, y: np.linalg.norm(x - y)),
        (Sphere(3), lambda x, y: np.linalg.norm(x - y)),
        (SO3(), _chordal_rot),
        (SE3(L), lambda x, y: np.hypot(2 * L * _chordal_rot(x[:4], y[:4]), np.linalg.norm(x[4:] - y[4:]))),
        (Euclidean(3), lambda x, y: np.linalg.norm(x - y)),
        (SPD(3), lambda x, y: np.sqrt(max(_stein(x, y), 0.0))),
    ]


@pytest.mark.parametrize("case", range(6), ids=["S2", "S3", "SO3", "SE3", "R3", "SPD3"])
def test_proximity_metric_is_the_named_metric(case):
    """metric(proximity) equals an independent closed form, is symmetric, increases with the
    proximity and obeys the triangle inequality (what the bounded check's proof needs)."""
    m, oracle = _metric_cases()[case]
    rng = np.random.default_rng(40 + case)
    pts = [m.random_point(rng) for _ in range(24)]
    # include near-coincident points, where √ of a rounded difference is most fragile
    pts += [m.exp(p, m.random_tangent(p, rng, 1e-7)) for p in pts[:4]]

    m = projection_for(m)

    def d(x, y):
        fx, fy = m.proximity_features(x), m.proximity_features(y)
        return float(m.proximity_metric(m.proximity_from_features(fx, fy)))

    prox, met = [], []
    for i, x in enumerate(pts):
        for y in pts[i + 1:i + 6]:
            assert d(x, y) == pytest.approx(oracle(x, y), abs=1e-7, rel=1e-9)
            assert d(x, y) == pytest.approx(d(y, x), abs=1e-12)
            fx, fy = m.proximity_features(x), m.proximity_features(y)
            prox.append(float(m.proximity_from_features(fx, fy)))
            met.append(d(x, y))
    order = np.argsort(prox)
    assert np.all(np.diff(np.asarray(met)[order]) >= -1e-12)     # ordered like the proximity
    worst = 0.0
    for _ in range(400):
        a, b, c = (pts[k] for k in rng.choice(len(pts), 3, replace=False))
        worst = max(worst, d(a, c) - d(a, b) - d(b, c))
    assert worst <= 1e-9, worst


def test_proximity_metric_unknown_for_a_redefined_proximity():
    class Odd(ManifoldProjection):
        def proximity(self, x, y):       # not a function of a metric that we know
            return float(np.sum(np.abs(x - y) ** 3))
    assert Odd(Euclidean(2)).proximity_metric(1.0) is None
    assert projection_for(Euclidean(2)).proximity_metric(4.0) == pytest.approx(2.0)


def test_bounded_check_only_where_the_metric_belongs_to_the_proximity():
    from cdsm_casadi import SPD
    from cdsm_casadi.symbolic.rollout import has_proximity_metric

    class Squashed(Sphere):
        pass

    class SquashedProjection(SphereProjection):
        def proximity(self, x, y):       # a different function: Sphere's metric no longer fits
            return -np.tanh(3 * (x @ y)) if isinstance(x, np.ndarray) else -ca.tanh(3 * ca.dot(x, y))
    register_projection(Squashed, SquashedProjection)
    assert all(has_proximity_metric(m) for m in (Sphere(), SO3(), SE3(0.1), Euclidean(2), SPD(3)))
    assert not has_proximity_metric(Squashed())
