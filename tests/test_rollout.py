"""Warm-started rollouts (cdsm_casadi.symbolic.rollout) against the full projection at every step, and the
global check where the nearest basin jumps: a curve that crosses itself, checked step by step
against a brute-force projection."""
from __future__ import annotations

import sys

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.symbolic.projection import SphereProjection, projection_for, register_projection

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_ds import random_curve  # noqa: E402

#: warm-started vs full-projection rollouts (max |ΔX| over 200 steps). Not derived: a measured
#: number with margin. The full projection keeps the best of its Newton iterates by φ, flat to
#: rounding over ≈ √ε (conftest.phase_resolution: ~1e-8 where φ'' ≈ 10); the warm Newton stops
#: after a step ≤ NEWTON_TOL = 3e-5, leaving ≈ C·(3e-5)², C = |φ'''|/(2φ''). Near the slow end of
#: a LASA curve (s ≈ 0.996, |γ'| ≈ 0.4–1.3) both are worse: the full projection's phase was
#: measured 2e-7 – 5.4e-7 off a brentq reference (Sshape, Spoon), ≈ 4× its rounding resolution,
#: and a step's f moves by |∂f/∂s| ≈ 2–7 per unit phase. A per-step bound DT·|∂f/∂s|·(δs_full
#: + δs_warm) summed over the steps is ~1e-6 – 1e-2 (vacuous where φ'' ≤ 0), so the trajectories
#: are compared at a fixed level: largest seen 1.4e-7 (Sshape; OPENBLAS_CORETYPE unset, Haswell
#: and Prescott alike), 1e-6 leaves 7×. Was 2e-7 ("measured ≤ 4e-8"), 1.4× above that.
TOL_WARM = 1e-6
DT, STEPS = 0.01, 200
GOAL = np.array([0.0, 0.0, 1.0])


def lasa_starts(demos, rng):
    """The benchmark's starts: each demo's first point, and randomised ones around the goal."""
    M = cd.Sphere()
    X0 = np.stack([d[0] for d in demos])
    v = M.log(GOAL, X0) + np.c_[rng.uniform(-1, 1, (len(demos), 2)), np.zeros(len(demos))]
    return np.concatenate([X0, M.exp(GOAL, v)])


@pytest.mark.parametrize("shape", ["Angle", "Sshape", "Snake", "Spoon", "Worm"])
def test_warm_matches_full_projection_on_lasa(shape):
    demos = cd.datasets.lasa_s2(shape)
    curve = cd.fit_curve(cd.Sphere(), demos, 6, end="mean", trim_rest=0.01)
    ds = cd.CurveDS(curve)
    X0 = lasa_starts(demos, np.random.default_rng(0))
    Xw, st = ds.rollout(X0, DT, STEPS, return_stats=True)
    Xc, sc = ds.rollout(X0, DT, STEPS, warm_start=False, return_stats=True)
    assert sc["cold"] == X0.shape[0] * STEPS and sc["warm"] == 0
    assert st["warm"] >= 0.95 * X0.shape[0] * STEPS, st     # the warm path is what ran
    np.testing.assert_allclose(Xw, Xc, rtol=0, atol=TOL_WARM)


@pytest.mark.parametrize("name", ["SO3", "SE3", "R2"])
def test_warm_matches_full_projection_on_groups(name):
    M = {"SO3": cd.SO3(), "SE3": cd.SE3(length_scale=0.1), "R2": cd.Euclidean(2)}[name]
    curve = random_curve(M, J=4, seed=11)
    ds = cd.CurveDS(curve)
    rng = np.random.default_rng(5)
    base = curve(rng.uniform(0, 1, 8))
    X0 = M.exp(base, np.stack([M.random_tangent(b, rng, 0.3) for b in base]))
    Xw, st = ds.rollout(X0, DT, STEPS, return_stats=True)
    Xc = ds.rollout(X0, DT, STEPS, warm_start=False)
    assert st["warm"] >= 0.9 * X0.shape[0] * STEPS, st
    np.testing.assert_allclose(Xw, Xc, rtol=0, atol=TOL_WARM)


# -- a curve that crosses itself: the nearest basin jumps ------------------------------------
def loop_curve():
    """A loop on S² near the pole (an 'α': the arms at phases ≈ 0.2 and ≈ 0.8 cross)."""
    t = np.linspace(0.0, 1.0, 400)
    xy = np.c_[0.8 * (t - 0.5) + 0.25 * np.sin(2 * np.pi * t), 0.25 * (1 - np.cos(2 * np.pi * t))]
    demo = cd.Sphere().exp(GOAL, np.c_[xy, np.zeros_like(t)])
    return cd.fit_curve(cd.Sphere(), [demo], 6, end=demo[-1])


def brute_phase(curve, x, n=200001):
    s = np.linspace(0.0, 1.0, n)
    return s[np.argmax(curve(s) @ x)]       # nearest on S²: largest x·γ(s)


def test_basin_jump_takes_the_global_projection():
    curve = loop_curve()
    M = curve.manifold
    ds = cd.CurveDS(curve, k_nc=1.0)
    # start beside the first arm: riding along it, the state crosses the second arm
    s0 = 0.05
    n0 = np.cross(curve(s0), curve.velocity(s0))
    x0 = M.exp(curve(s0), 0.06 * n0 / np.linalg.norm(n0))
    Xc = ds.rollout(x0, DT, STEPS, warm_start=False)
    Xw, st = ds.rollout(x0, DT, STEPS, return_stats=True)
    Xl = ds.rollout(x0, DT, STEPS, check_every=0)
    # the independent oracle: along the rollout the brute-force phase jumps between the arms
    sb = np.array([brute_phase(curve, x) for x in Xw[:-1]])
    jumps = np.flatnonzero(np.abs(np.diff(sb)) > 0.3)
    assert jumps.size >= 1, "the test curve must make the nearest basin jump"
    assert st["rejected"] >= 1, st                         # the check caught it ...
    assert st["full_checks"] < st["warm"] / 2, st          # ... mostly by the bounded form
    np.testing.assert_allclose(Xw, Xc, rtol=0, atol=TOL_WARM)   # ... and took the global basin
    # without the check the warm start stays on the first arm: a different trajectory
    assert np.max(M.dist(Xl, Xw)) > 0.05
    # every step used the brute-force nearest phase, except within the grid's resolution of a
    # tie (right at the crossing the full projection's 16 samples per segment cannot tell the
    # arms apart): there the distance it reaches exceeds the brute-force one by less than half a
    # grid spacing of arc length
    e = ds.evaluate(Xw[:-1])
    far = np.abs(e["sigma"] - sb) > 1e-3
    assert far.sum() <= 3, np.flatnonzero(far)
    s = np.linspace(0, 1, 2001)
    half_spacing = 0.5 / (16 * curve.n_segments) * np.max(np.linalg.norm(curve.velocity(s), axis=1))
    excess = M.dist(Xw[:-1][far], e["pi"][far]) - M.dist(Xw[:-1][far], curve(sb[far]))
    assert np.all(excess <= half_spacing), (excess, half_spacing)
    # and its f reproduces each warm-started step
    step = M.exp(Xw[:-1], DT * e["f"])
    np.testing.assert_allclose(step, Xw[1:], rtol=0, atol=TOL_WARM)


class SphereNoBound(cd.Sphere):
    """S² without a known proximity metric: every global check recomputes every grid sample."""


class NoBoundProjection(SphereProjection):
    def proximity_metric(self, p):
        return None


register_projection(SphereNoBound, NoBoundProjection)


@pytest.mark.parametrize("case", ["loop", "Sharpc", "Spoon"])
def test_bounded_check_decides_as_the_full_check(case):
    """The bounded check (window + triangle-inequality bound on the far samples) only skips work:
    rollouts equal, bit for bit, those of the same DS whose every check recomputes every sample."""
    if case == "loop":
        curve = loop_curve()
        s0 = np.linspace(0.02, 0.3, 6)
        n0 = np.cross(curve(s0), curve.velocity(s0))
        X0 = cd.Sphere().exp(curve(s0), 0.06 * n0 / np.linalg.norm(n0, axis=1, keepdims=True))
    else:
        demos = cd.datasets.lasa_s2(case)
        curve = cd.fit_curve(cd.Sphere(), demos, 6, end="mean", trim_rest=0.01)
        X0 = lasa_starts(demos, np.random.default_rng(3))
    exact = cd.BezierCurve.from_vector(SphereNoBound(), curve.n_segments, curve.to_vector()).with_timing(curve.timing)
    ds_b, ds_e = cd.CurveDS(curve, k_nc=1.0), cd.CurveDS(exact, k_nc=1.0)
    Xb, sb = ds_b.rollout(X0, DT, STEPS, return_stats=True)
    Xe, se = ds_e.rollout(X0, DT, STEPS, return_stats=True)
    assert se["full_checks"] >= se["warm"], se             # every check recomputed every sample
    assert sb["full_checks"] < 0.3 * sb["warm"], sb
    assert {k: sb[k] for k in ("cold", "warm", "newton", "rejected")} == \
        {k: se[k] for k in ("cold", "warm", "newton", "rejected")}
    np.testing.assert_array_equal(Xb, Xe)


def test_rollout_options_are_checked():
    ds = cd.CurveDS(random_curve(cd.Sphere(), seed=1))
    with pytest.raises(ValueError, match="check_every"):
        ds.rollout(np.array([0.0, 0.0, 1.0]), 0.01, 5, check_every=-2)


@pytest.mark.parametrize("threads", [2, 3, 8])
def test_threaded_batch_equals_one_thread(threads):
    """The batch split over POSIX threads in C: the same states and counters as one thread
    (each start is independent), with more threads than starts too."""
    demos = cd.datasets.lasa_s2("Angle")
    curve = cd.fit_curve(cd.Sphere(), demos, 6, end="mean", trim_rest=0.01)
    ds = cd.CurveDS(curve)
    X0 = lasa_starts(demos, np.random.default_rng(1))[:5]
    X1, s1 = ds.rollout(X0, DT, STEPS, return_stats=True)
    ds.rollout_threads = threads
    Xt, st = ds.rollout(X0, DT, STEPS, return_stats=True)
    np.testing.assert_array_equal(Xt, X1)
    assert st == s1


# -- the sphere's closed-form Newton derivatives -----------------------------------------------
@pytest.mark.parametrize("theta", [0.0, 1e-6, 0.05, 0.3, 0.316, 0.32, 1.0, 2.5, 3.1])
def test_sphere_segment_derivatives_match_differentiation(theta):
    """SphereProjection.projection_segment_derivatives (the warm Newton step's kernel) against forward
    differentiation of −x·exp_p(u(s)) and against central differences, on both sides of its
    series switch (θ² = 0.1) and up to θ near π."""
    import casadi as ca
    rng = np.random.default_rng(int(theta * 1000) + 3)
    M = cd.Sphere()
    p = M.random_point(rng)
    x = M.exp(p, M.random_tangent(p, rng, 0.4))
    w2, w3 = (M.random_tangent(p, rng, 1.0) for _ in range(2))
    k0, k1, s0 = 0.2, 0.5, 0.41
    t0 = (s0 - k0) / (k1 - k0)
    scale = theta / max(np.linalg.norm(2 * (1 - t0) * t0 * w2 + t0 * t0 * w3), 1e-300)
    w2, w3 = scale * w2, scale * w3                    # |u(s0)| = θ

    s = ca.SX.sym("s")
    t = (s - k0) / (k1 - k0)
    phi_ad = -ca.dot(ca.DM(x), M.exp(ca.DM(p), 2 * (1 - t) * t * ca.DM(w2) + t * t * ca.DM(w3)))
    g_ad = ca.jacobian(phi_ad, s)
    ad = ca.Function("ad", [s], [phi_ad, g_ad, ca.jacobian(g_ad, s)])
    inv = 1 / (k1 - k0)
    closed = ca.Function("closed", [s], list(projection_for(M).projection_segment_derivatives(
        ca.DM(x), ca.DM(p), ca.DM(w2), ca.DM(w3), (s - k0) * inv, inv)))
    want, got = [float(v) for v in ad(s0)], [float(v) for v in closed(s0)]
    # closed form vs AD of the same φ: different formulas, both backward stable; the series
    # branch (θ² < 0.1) truncates below 1e-16 (test_sphere_segment_series_tables); the
    # derivatives carry 1/(k1 − k0)² ≈ 11 and θ-cancellations of a few ulps
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-13)

    def phi(sv):           # numpy oracle: the sphere's exp written out, no CasADi
        tv = (sv - k0) / (k1 - k0)
        u = 2 * (1 - tv) * tv * w2 + tv * tv * w3
        n = np.linalg.norm(u)
        return -x @ (np.cos(n) * p + (np.sinc(n / np.pi) * u))
    h = 1e-5
    fd_g = (phi(s0 + h) - phi(s0 - h)) / (2 * h)
    h = 1e-4
    fd_h = (phi(s0 + h) - 2 * phi(s0) + phi(s0 - h)) / h ** 2
    assert got[0] == pytest.approx(phi(s0), abs=1e-14)     # same formula, |φ| ≤ 1: a few ulps
    assert got[1] == pytest.approx(fd_g, abs=1e-6 * max(1, abs(fd_g)))
    assert got[2] == pytest.approx(fd_h, abs=1e-4 * max(1, abs(fd_h)))


@pytest.mark.parametrize("z", [0.5, 1.0, 4.0])
def test_sphere_segment_series_tables(z):
    """The series of C(z) = cos√z, S(z) = sin√z/√z, S' and S'' behind the closed form, evaluated
    well beyond their switch (z = 0.1), where their last coefficients count, against the closed
    forms written with numpy's cos/sin. C and S (9 terms) are compared up to z = 1 (truncation
    < 1e-16 there), S' (10 terms) and S'' (12 terms) up to z = 4 (truncation < 1e-15)."""
    from cdsm_casadi.core._ops import polyval
    from cdsm_casadi.symbolic import projection as sp
    q = np.sqrt(z)
    C, S = np.cos(q), np.sin(q) / q
    d1 = (C - S) / (2 * z)
    d2 = -(0.5 * S + 3 * d1) / (2 * z)
    tables = [(sp._DSINC_Z, d1), (sp._DDSINC_Z, d2)] + ([(sp._COS_Z, C), (sp._SINC_Z, S)] if z <= 1 else [])
    for coef, want in tables:
        assert polyval(coef, z) == pytest.approx(want, rel=1e-12, abs=1e-15)
