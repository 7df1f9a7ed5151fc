"""Variable damping (issue 7): covariances, damping matrices, SPD curves, the damped DS."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

import cdsm_casadi as cd
from cdsm_casadi.extensions import damping as dm


# ------------------------------------------------------------------------------ fixtures --
@pytest.fixture(scope="module")
def r2_task():
    """Planar demos spreading in the middle of a fitted Euclidean curve."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 120)
    base = np.stack([np.cos(np.pi * t), np.sin(np.pi * t)], axis=1) * (1 - t)[:, None] + t[:, None] * 0
    demos = []
    for _ in range(6):
        bump = np.sin(np.pi * t)[:, None] * rng.normal(scale=0.08, size=2)
        demos.append(base + bump)
    curve = cd.fit_curve(cd.Euclidean(2), demos, n_segments=4, end="mean")
    return curve, demos


@pytest.fixture(scope="module")
def se3_task():
    M = cd.SE3(length_scale=0.1)
    demos, _ = cd.datasets.se3_demos(n_demos=5, rng=1, length_scale=0.1, noise=0.05)
    curve = cd.fit_curve(M, demos, n_segments=4, end="mean")
    return curve, demos


# -------------------------------------------------------------------- Sym(n) coordinates --
def test_sym_vec_isometry_and_inverse():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 4, 4))
    W = A + np.swapaxes(A, 1, 2)
    v = dm.sym_to_vec(W)
    assert v.shape == (5, 10)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), np.linalg.norm(W, axis=(1, 2)), rtol=1e-14)
    np.testing.assert_allclose(dm.vec_to_sym(v), W, atol=1e-14)


# ----------------------------------------------------------------------------- statistics --
def _resampled_euclidean(demo, s_grid):
    """Independent resampling for ℝⁿ: np.interp per coordinate on uniform time."""
    t = np.linspace(0.0, 1.0, demo.shape[0])
    return np.stack([np.interp(s_grid, t, demo[:, c]) for c in range(demo.shape[1])], axis=1)


@pytest.mark.parametrize("ddof", [0, 1])
def test_covariance_matches_numpy_cov(r2_task, ddof):
    curve, demos = r2_task
    st = dm.phase_statistics(curve, demos, n_phases=30, ddof=ddof)
    g = curve(st.phases)
    logs = np.stack([_resampled_euclidean(d, st.phases) - g for d in demos])   # (K, S, 2)
    for i in range(st.phases.size):
        ref = np.cov(logs[:, i, :], rowvar=False, ddof=ddof)
        np.testing.assert_allclose(st.cov[i], ref, atol=1e-13)
        np.testing.assert_allclose(st.mean[i], logs[:, i, :].mean(axis=0), atol=1e-13)


def test_single_and_identical_demos_are_defined(r2_task):
    curve, demos = r2_task
    for ds_ in ([demos[0]], [demos[0], demos[0].copy(), demos[0].copy()]):
        s, D, st = dm.damping_matrices(curve, ds_, d=0.05, n_phases=10)
        np.testing.assert_allclose(st.cov, 0.0, atol=1e-30)      # mean of equal values: round-off only
        np.testing.assert_allclose(D, np.broadcast_to(np.eye(2) / 0.05, D.shape), rtol=1e-14)
    with pytest.raises(ValueError, match="ddof=1 needs at least 2 demos"):
        dm.phase_statistics(curve, [demos[0]], ddof=1)


def test_damping_is_inverse_of_regularised_covariance(se3_task):
    curve, demos = se3_task
    s, D, st = dm.damping_matrices(curve, demos, d=1e-3, n_phases=40)
    assert D.shape == (40, 6, 6) and st.cov.shape == (40, 6, 6)
    # a full covariance: off-diagonal terms are there (not a diagonal-only estimate)
    off = np.abs(st.cov - np.einsum("sii->si", st.cov)[..., None] * np.eye(6)).max()
    assert off > 1e-3 * np.abs(st.cov).max()
    ref = np.linalg.inv(st.cov + 1e-3 * np.eye(6))
    np.testing.assert_allclose(D, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    np.testing.assert_array_equal(D, np.swapaxes(D, 1, 2))
    assert np.all(np.linalg.eigvalsh(D) > 0)
    D1 = dm.damping_from_covariance(st.cov, 1e-3, scale=1e-3)
    assert np.all(np.linalg.eigvalsh(D1) <= 1 + 1e-12)


def test_projection_alignment_removes_timing(r2_task):
    """Demos that are the same path at different speeds: time alignment sees spread along the
    curve, projection alignment sees (almost) none."""
    curve, _ = r2_task
    s = np.linspace(0, 1, 200)
    demos = [curve(s ** p) for p in (0.8, 1.0, 1.25)]
    st_t = dm.phase_statistics(curve, demos, n_phases=20, align="time")
    st_p = dm.phase_statistics(curve, demos, n_phases=20, align="projection")
    assert np.trace(st_p.cov, axis1=1, axis2=2).max() < 1e-2 * np.trace(st_t.cov, axis1=1, axis2=2).max()


def test_statistics_bad_input(r2_task):
    curve, demos = r2_task
    bad = demos[0].copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="sample 5 is not finite"):
        dm.phase_statistics(curve, [bad, demos[1]])
    with pytest.raises(ValueError, match="align"):
        dm.phase_statistics(curve, demos, align="dtw")
    with pytest.raises(ValueError, match="positive"):
        dm.damping_from_covariance(np.eye(2), d=0.0)
    with pytest.raises(ValueError, match="negative eigenvalue"):
        dm.damping_from_covariance(np.diag([1.0, -0.5]), d=0.1)
    with pytest.raises(ValueError, match="not symmetric"):
        dm.damping_from_covariance(np.array([[1.0, 0.5], [0.0, 1.0]]), d=0.1)
    with pytest.raises(ValueError, match="vector tangent space"):
        dm.phase_statistics(cd.BezierCurve(cd.SPD(2), np.eye(2)[None], np.zeros((1, 2, 2)),
                                           np.zeros((1, 2, 2))), [np.stack([np.eye(2)] * 5)])


# ------------------------------------------------------------------------- SPD curves --
def _le_dist(A, B):
    return np.linalg.norm(sla.logm(A).real - sla.logm(B).real)


def test_log_euclidean_fit_recovers_an_exact_curve():
    """Matrices on a known log-Euclidean quadratic Bézier (J = 1) are fitted exactly."""
    rng = np.random.default_rng(5)

    def sym(a):
        return 0.5 * (a + a.T)
    W0, W1, W2 = (sym(rng.normal(size=(6, 6))) * 0.4 for _ in range(3))
    s = np.linspace(0, 1, 25)
    W = [(1 - t) ** 2 * W0 + 2 * (1 - t) * t * W1 + t * t * W2 for t in s]
    D = np.stack([sla.expm(w) for w in W])
    sc = dm.fit_damping_curve(s, D, n_segments=1)
    err = max(_le_dist(sc(si), Di) for si, Di in zip(s, D))
    assert err < 1e-6
    assert sc.info["residual_mean"] < 1e-6


def test_fitted_damping_curve_passes_through_data_within_its_residual(se3_task):
    curve, demos = se3_task
    s, D, _ = dm.damping_matrices(curve, demos, d=1e-2, n_phases=40, scale=1e-2)
    sc = dm.fit_damping_curve(s, D, n_segments=4)
    dists = np.array([_le_dist(sc(si), Di) for si, Di in zip(s, D)])   # scipy's logm as the oracle
    np.testing.assert_allclose(dists.mean(), sc.info["residual_mean"], rtol=1e-6)
    spread = np.mean([_le_dist(Di, D.mean(axis=0)) for Di in D])
    assert dists.mean() < 0.35 * spread and dists.max() < spread   # it follows the data, not just their mean
    Ds = sc(np.linspace(0, 1, 101))
    assert np.all(np.linalg.eigvalsh(Ds) > 0)
    np.testing.assert_allclose(Ds, np.swapaxes(Ds, 1, 2), atol=1e-14)


def test_affine_invariant_fit_small_n(r2_task):
    curve, demos = r2_task
    s, D, _ = dm.damping_matrices(curve, demos, d=1e-2, n_phases=24, scale=1e-2)
    sc = dm.fit_damping_curve(s, D, n_segments=2, metric="affine-invariant")
    assert isinstance(sc, dm.SPDBezierDamping)
    M = cd.SPD(2)
    d = np.array([M.dist(sc(si), Di) for si, Di in zip(s, D)])
    np.testing.assert_allclose(d.mean(), sc.info["residual_mean"], rtol=1e-6)
    np.testing.assert_allclose(sc.power(0.3, 0.4), sla.fractional_matrix_power(sc(0.3), 0.4).real, atol=1e-10)


def test_log_euclidean_schedule_beyond_the_expm_range_is_refused():
    s = np.linspace(0, 1, 10)
    D = np.stack([np.diag([np.exp(25.0), np.exp(-20.0)])] * 10)      # gains spanning e^45
    with pytest.raises(ValueError, match="span a factor"):
        dm.fit_damping_curve(s, D, n_segments=1)


def test_fit_damping_curve_bad_input():
    s = np.linspace(0, 1, 5)
    D = np.stack([np.eye(3)] * 5)
    D[2] = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r"D\[2\] is not symmetric positive definite"):
        dm.fit_damping_curve(s, D)
    with pytest.raises(ValueError, match="at least 3"):
        dm.fit_damping_curve(s[:2], np.stack([np.eye(3)] * 2))
    with pytest.raises(ValueError, match="metric"):
        dm.fit_damping_curve(s, np.stack([np.eye(3)] * 5), metric="bures")


def test_linear_diagonal_schedule():
    sch = dm.LinearDiagonalDamping(6, 0.5, 2.0)
    np.testing.assert_allclose(sch(np.array([0.0, 0.5, 1.0])),
                               np.stack([np.eye(6) * g for g in (0.5, 1.25, 2.0)]), rtol=1e-15)
    np.testing.assert_allclose(sch.power(0.5, 0.3), np.eye(6) * 1.25 ** 0.3, rtol=1e-14)
    with pytest.raises(ValueError, match="positive gain"):
        dm.LinearDiagonalDamping(6, 0.0, 2.0)


# ------------------------------------------------------------------------- damped DS --
@pytest.fixture(scope="module")
def se3_vds(se3_task):
    curve, demos = se3_task
    s, D, _ = dm.damping_matrices(curve, demos, d=1e-2, n_phases=40, scale=1e-2)
    sc = dm.fit_damping_curve(s, D, n_segments=4)
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=2.0, k_g=8.0)
    return dm.VariableDampingDS(ds, sc, threshold=0.05), ds


def test_blend_is_identity_on_the_curve(se3_vds):
    vds, ds = se3_vds
    X = vds.curve(np.linspace(0.02, 0.98, 15))
    e = vds.evaluate(X)
    # SE(3): φ = ½ d², rounded to ε·d·|x|, so on the curve a tie among Newton iterates leaves
    # d ≤ 4·phi_ulps·ε·|x| ~ 1e-14 (conftest.PROJ_TOL; S²'s −x·γ would leave ~1e-8)
    assert np.all(e["dist"] < 1e-9)
    assert np.all(e["alpha"] < 1e-20)            # smoothstep of a round-off distance
    np.testing.assert_allclose(e["D"], np.broadcast_to(np.eye(6), e["D"].shape), atol=1e-14)
    np.testing.assert_allclose(e["Df"], ds.evaluate(X)["f"], atol=1e-12)


def test_blend_matches_fractional_power(se3_vds):
    """Off the curve D(x) = D(s̃)^α, α = smoothstep(d / threshold), against scipy's power."""
    vds, ds = se3_vds
    M = vds.manifold
    rng = np.random.default_rng(7)
    checked = {"partial": 0, "full": 0}
    for _ in range(40):
        s0 = rng.uniform(0.1, 0.9)
        xi = rng.normal(size=6)
        xi *= rng.uniform(0.005, 0.12) / np.linalg.norm(xi)
        x = M.exp(vds.curve(s0), xi)
        e = vds.evaluate(x)
        d = M.dist(x, e["pi"])
        u = min(d / 0.05, 1.0)
        a = u * u * (3 - 2 * u)
        ref = sla.fractional_matrix_power(vds.schedule(e["s"]), a).real
        np.testing.assert_allclose(e["D"], ref, atol=1e-9)
        np.testing.assert_allclose(e["Df"], ref @ ds.evaluate(x)["f"], atol=1e-8)
        checked["full" if a == 1.0 else "partial"] += 1
    assert checked["partial"] > 5 and checked["full"] > 5


def test_linear_schedule_on_sphere_keeps_velocities_tangent():
    demos = cd.datasets.lasa_s2("Angle")
    curve = cd.fit_curve(cd.Sphere(), demos, n_segments=6, end="mean", trim_rest=0.01)
    ds = cd.CurveDS(curve)
    vds = dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(3, 0.5, 2.0), threshold=0.05)
    rng = np.random.default_rng(2)
    X = cd.Sphere().random_point(rng, 50)
    e = vds.evaluate(X)
    np.testing.assert_allclose(np.einsum("bi,bi->b", X, e["Df"]), 0.0, atol=1e-12)
    far = e["dist"] > 0.05
    g = 0.5 + 1.5 * e["s"][far]
    f = ds.evaluate(X[far])["f"]
    np.testing.assert_allclose(e["Df"][far], g[:, None] * f, atol=1e-12)   # diag gain g·I, f ⟂ x already
    X1 = vds.rollout(X[:3], 0.01, 400)
    assert np.all(cd.Sphere().dist(X1[:, -1], curve.end_point) < 0.05)


def test_damped_ds_bad_input(se3_task):
    curve, _ = se3_task
    ds = cd.CurveDS(curve, k_nc=2.0)
    with pytest.raises(ValueError, match="3×3 but SE3"):
        dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(3))
    with pytest.raises(ValueError, match="threshold"):
        dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(6), threshold=0.0)
    vds = dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(6))
    with pytest.raises(ValueError, match="non-finite"):
        vds(np.full(7, np.nan))


# ---------------------------------------------------------------------- generated C --
@pytest.fixture(scope="module")
def se3_vds_c(se3_vds, tmp_path_factory):
    vds, _ = se3_vds
    out = tmp_path_factory.mktemp("vds_c")
    return vds, vds.generate(out, "vds_se3", flags=("-O1", "-Wall", "-Werror")), out


def _points_near(curve, M, rng, n=30):
    pts = [curve(0.0), curve(1.0), curve(0.5)]
    for _ in range(n):
        xi = rng.normal(size=6)
        pts.append(M.exp(curve(rng.uniform(0, 1)), xi * rng.uniform(0.0, 0.15) / np.linalg.norm(xi)))
    pts.append(M.exp(curve(0.0), np.array([0, 0, 0, -0.3, 0, 0])))     # behind the start
    return pts


def test_generated_damping_matches_python(se3_vds_c):
    vds, ev, _ = se3_vds_c
    M = vds.manifold
    for x in _points_near(vds.curve, M, np.random.default_rng(11)):
        e, c = vds.evaluate(x), ev.damping(x)
        np.testing.assert_allclose(c["D"], e["D"], atol=1e-12)
        np.testing.assert_allclose(c["Df"], e["Df"], atol=1e-12)
        np.testing.assert_allclose(ev.f(x), e["Df"], atol=1e-12)
        np.testing.assert_allclose(c["f"], e["f"], atol=1e-12)
        # the generated C and the in-process graph: the same SX graph, the same operations in
        # the same order, so even the projection's choice among tying iterates is the same
        assert abs(c["dist"] - e["dist"]) < 1e-12 and abs(c["s"] - e["s"]) < 1e-12
        np.testing.assert_allclose(c["pi"], e["pi"], atol=1e-12)
    X = np.stack(_points_near(vds.curve, M, np.random.default_rng(12), 10))
    np.testing.assert_allclose(ev.f_batch(X), vds(X), atol=1e-12)
    R = ev.rollout(X[:2], 0.01, 30)
    np.testing.assert_allclose(R, vds.rollout(X[:2], 0.01, 30), atol=1e-10)


def test_generated_damping_retargets_without_recompiling(se3_vds_c, se3_task):
    vds, ev, out = se3_vds_c
    curve, demos = se3_task
    M = vds.manifold
    # a new curve keeps the damping part of the parameters
    shifted = cd.BezierCurve(M, M.compose(np.array([1.0, 0, 0, 0, 0.02, 0, 0]), curve.base_points),
                             curve.w2, curve.w3)
    ev.set_curve(shifted)
    ref = cd.extensions.damping.VariableDampingDS(cd.CurveDS(shifted, k_tc=1.0, k_nc=2.0, k_g=8.0), vds.schedule, 0.05)
    x = M.exp(shifted(0.4), np.array([0.05, 0, 0.02, 0.03, -0.02, 0.01]))
    np.testing.assert_allclose(ev.damping(x)["Df"], ref(x), atol=1e-12)
    # another schedule and threshold of the same kind
    s, D, _ = dm.damping_matrices(shifted, demos, d=5e-2, n_phases=40, scale=5e-2)
    sc2 = dm.fit_damping_curve(s, D, n_segments=4)
    ev.set_damping(sc2, threshold=0.02)
    ref2 = dm.VariableDampingDS(ref.ds, sc2, 0.02)
    np.testing.assert_allclose(ev.damping(x)["D"], ref2.damping(x), atol=1e-12)
    with pytest.raises(cd.EvaluatorMismatch, match="linear-diagonal"):
        ev.set_damping(dm.LinearDiagonalDamping(6))
    with pytest.raises(AttributeError, match="no variable damping"):
        cd.CurveDS(curve).generate(out / "plain", "plain_se3", flags=("-O1",)).damping(x)


def test_damping_fallback_without_library(se3_vds, tmp_path):
    """No compiled library: the CasADi fallback gives the same damping, re-targets the same way."""
    from cdsm_casadi.execution import codegen
    vds, _ = se3_vds
    codegen.generate(vds, tmp_path, name="vfb", compile=False)
    with pytest.warns(UserWarning, match="falling back"):
        ev = cd.load_evaluator(tmp_path)
    x = vds.manifold.exp(vds.curve(0.3), np.array([0.05, 0, 0, 0.02, 0.03, 0]))
    c, e = ev.damping(x), vds.evaluate(x)
    for k in ("D", "Df", "f", "pi"):
        np.testing.assert_allclose(c[k], e[k], atol=1e-12)
    with pytest.raises(cd.EvaluatorMismatch, match="linear-diagonal"):
        ev.set_damping(dm.LinearDiagonalDamping(6, 0.5, 2.0))
    ev.set_damping(threshold=0.02)
    ref = dm.VariableDampingDS(vds.ds, vds.schedule, 0.02)
    np.testing.assert_allclose(ev.damping(x)["D"], ref.damping(x), atol=1e-12)
