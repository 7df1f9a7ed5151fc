"""Fitting composite Bézier curves to demonstrations with IPOPT (:func:`cdsm_casadi.curves.fitting.fit_curve`).

* Recovery: noisy synthetic demos on ℝ², S², SO(3), SE(3), SPD(2) (residual of the order of the
  noise, fitted curve closer to the truth than the noise), and noise-free samples of a random
  composite Bézier curve (recovered to ≲ 1e-6).
* End point: ``end="mean"`` and ``end=<point>`` hold exactly; off-manifold end points rejected.
* Gauss–Newton vs the exact-Hessian reference (LASA "Angle" on S², and SO(3)); compiled vs the
  CasADi virtual machine; quaternion sign flips; variable demo lengths and custom phases.
* Bad input: ``ValueError`` naming demo and sample; IPOPT failure: ``FitError``.

The NLP is built (and compiled) once per (manifold, J, per-segment sample slots, end mode) and
process, so the tests share one layout per manifold: K = 8 demos of N = 100 samples at uniform
phases (``time_warp=0``), J = 6, free end.  Tests that need another layout use
``compile=False``, which skips the C compiler (the VM is fast enough at these sizes).
"""
from __future__ import annotations

import numpy as np
import pytest

from cdsm_casadi import datasets as D
from cdsm_casadi.curves.curve import BezierCurve
from cdsm_casadi.curves.fitting import FitError, fit_curve, validate_demos
from cdsm_casadi.geometry.manifolds import SE3, SO3, SPD, Euclidean, Sphere

from conftest import EPS, FIT_TOL, manifold_id, random_bezier_curve, seed_of

J_FIT = 6
K_DEMOS, N_SAMPLES = 8, 100
NOISE = 0.02
FIT_MANIFOLDS = (Euclidean(2), Sphere(), SO3(), SE3(length_scale=0.5), SPD(2))
SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
PHASES = np.linspace(0.0, 1.0, 501)

fit_manifolds = pytest.mark.parametrize("m", FIT_MANIFOLDS, ids=manifold_id)


def _assert_chain_continuous(curve, tol=1e-12):
    """The fitted parameters satisfy C⁰ exactly (the NLP imposes it by construction: p_{j+1} is
    the graph's exp_{p_j}(w₃ⱼ)); recomputed here with the numpy exp, so the gap is the rounding
    between the two paths (TOL['backend'] = 1e-12)."""
    M = curve.manifold
    for j in range(curve.n_segments - 1):
        gap = float(M.dist(M.exp(curve.base_points[j], curve.w3[j]), curve.base_points[j + 1]))
        assert gap < tol, f"{M.name}: C⁰ gap {gap:.3g} at joint {j + 1}"


# -- shared data and fits (one NLP layout per manifold) -----------------------------------------
@pytest.fixture(scope="module")
def noisy():
    """``get(m) -> (demos, truth, fitted curve)``: K × N noisy demos of a smooth curve, fitted."""
    cache = {}

    def get(m):
        if m not in cache:
            demos, truth = D.synthetic_demos(m, K_DEMOS, N_SAMPLES, noise=NOISE,
                                             rng=seed_of("fit", m.name), time_warp=0.0)
            cache[m] = (demos, truth, fit_curve(m, demos, J_FIT))
        return cache[m]

    return get


@pytest.fixture(scope="module")
def lasa_angle():
    """LASA "Angle" on S², every 5th sample plus the last (7 × 201), fitted with end="mean"."""
    try:
        demos = [d[np.r_[0:d.shape[0]:5, d.shape[0] - 1]] for d in D.lasa_s2("Angle")]
    except ImportError as exc:
        pytest.skip(str(exc))
    return demos, fit_curve(Sphere(), demos, J_FIT, end="mean")


# -- recovery -----------------------------------------------------------------------------------
@fit_manifolds
def test_recovers_noisy_synthetic_curve(m, noisy):
    demos, truth, curve = noisy(m)
    info = curve.info
    assert info["status"] in SUCCESS, info
    assert info["n_samples"] == K_DEMOS * N_SAMPLES
    # The perturbation is a smooth random field of RMS ≈ NOISE per demo: the data sit about
    # NOISE from the fit, and the fit (an average of K demos) about NOISE/√K from the truth.
    # Measured: residual 0.44–0.89 NOISE, truth 0.15–0.36 NOISE (mean), ≤ 0.7 NOISE (max).
    assert 0.3 * NOISE < info["residual_mean"] < 1.5 * NOISE, info
    err = np.asarray(m.dist(curve(PHASES), truth(PHASES)))
    assert err.mean() < 0.5 * NOISE, f"{m.name}: mean distance to the truth {err.mean():.3g}"
    assert err.mean() < 0.75 * info["residual_mean"]
    assert err.max() < 1.0 * NOISE, f"{m.name}: max distance to the truth {err.max():.3g}"
    _assert_chain_continuous(curve)
    # the reported residual is the mean geodesic distance of the samples to the fit
    d = [m.dist(curve(np.linspace(0, 1, N_SAMPLES)), x) for x in demos]
    # the same distances averaged in another grouping: summation rounding ≤ n·ε·max d
    assert abs(np.mean(d) - info["residual_mean"]) <= info["n_samples"] * EPS * np.max(d)


@fit_manifolds
def test_recovers_exact_composite_bezier(m):
    """Noise-free samples of a curve in the model class are fitted to (numerical) zero."""
    truth = random_bezier_curve(m, J_FIT, np.random.default_rng(seed_of("exact", m.name)), size=0.3)
    demos, _ = D.synthetic_demos(m, K_DEMOS, N_SAMPLES, noise=0.0, ground_truth=truth,
                                 time_warp=0.0, rng=0)
    # every sample (no rest trim): these random curves slow down to 0.4 × their mean speed near
    # the start, which the default trim takes for a rest; exact recovery needs all the samples
    curve = fit_curve(m, demos, J_FIT, trim_rest=0)
    assert curve.info["status"] in SUCCESS
    assert curve.info["residual_mean"] < FIT_TOL["exact_fit"], curve.info   # measured ≲ 1e-14
    err = np.asarray(m.dist(curve(PHASES), truth(PHASES)))
    assert err.max() < FIT_TOL["exact_fit"], f"{m.name}: max distance to the truth {err.max():.3g}"
    # same control points: quaternion signs aside, the parametrisation is unique
    for j in range(J_FIT):
        assert float(m.dist(curve.base_points[j], truth.base_points[j])) < FIT_TOL["exact_fit"]
        assert np.abs(curve.w2[j] - truth.w2[j]).max() < FIT_TOL["exact_fit"]
        assert np.abs(curve.w3[j] - truth.w3[j]).max() < FIT_TOL["exact_fit"]


# -- end point ----------------------------------------------------------------------------------
def test_end_mean_on_lasa(lasa_angle):
    demos, curve = lasa_angle
    sphere = Sphere()
    assert curve.info["status"] in SUCCESS
    # every LASA demo ends at the goal, mapped to the north pole: so is their mean
    np.testing.assert_allclose(curve.end_point, D.NORTH_POLE, rtol=0, atol=FIT_TOL["end"])
    np.testing.assert_allclose(curve(1.0), D.NORTH_POLE, rtol=0, atol=FIT_TOL["end"])
    # the Karcher mean is a stationary point of Σ d(·, x_k)²: Σ log_{γ(1)} x_k = 0
    last = np.stack([d[-1] for d in demos])
    # karcher_mean stops once its mean step is < 1e-12: Σ over the K = 7 demos ≤ 7e-12 plus one
    # more contraction of the fixed-point iteration; FIT_TOL['end'] = 1e-10
    grad = sphere.log(np.broadcast_to(curve.end_point, last.shape), last).sum(axis=0)
    assert np.linalg.norm(grad) < FIT_TOL["end"]


def test_end_mean_of_scattered_end_points():
    """Demos that do not end at one point: γ(1) is their Karcher mean (first-order condition)."""
    sphere = Sphere()
    try:
        demos = [d[::5] for d in D.lasa_s2("Angle")]     # drops the last sample (the goal)
    except ImportError as exc:
        pytest.skip(str(exc))
    curve = fit_curve(sphere, demos, J_FIT, end="mean", compile=False)
    assert curve.info["status"] in SUCCESS
    last = np.stack([d[-1] for d in demos])
    assert float(np.min(sphere.dist(curve.end_point, last))) > 1e-4    # not one of the points
    grad = sphere.log(np.broadcast_to(curve.end_point, last.shape), last).sum(axis=0)
    assert np.linalg.norm(grad) < FIT_TOL["end"]


def test_end_at_given_point_sphere(lasa_angle):
    demos, _ = lasa_angle                       # same sample layout: the same compiled NLP
    sphere = Sphere()
    goal = sphere.exp(D.NORTH_POLE, np.array([0.05, -0.03, 0.0]))
    curve = fit_curve(sphere, demos, J_FIT, end=goal)
    assert curve.info["status"] in SUCCESS
    np.testing.assert_allclose(curve.end_point, goal, rtol=0, atol=FIT_TOL["end"])
    np.testing.assert_allclose(curve(1.0), goal, rtol=0, atol=FIT_TOL["end"])
    # a list works as well as an array
    again = fit_curve(sphere, demos, J_FIT, end=goal.tolist())
    assert np.array_equal(again.to_vector(), curve.to_vector())


@pytest.mark.parametrize("m", [SO3(), Euclidean(2)], ids=manifold_id)
def test_end_at_given_point(m, noisy):
    demos, truth, _ = noisy(m)
    goal = m.exp(truth(1.0), 0.1 * np.ones(m.tangent_shape))
    curve = fit_curve(m, demos, J_FIT, end=goal, compile=False)
    assert curve.info["status"] in SUCCESS
    assert float(m.dist(curve.end_point, goal)) < FIT_TOL["end"]    # SO(3): up to the sign of q
    np.testing.assert_allclose(np.abs(curve.end_point), np.abs(goal), rtol=0, atol=FIT_TOL["end"])


@pytest.mark.parametrize("m, bad", [
    (Sphere(), [0.0, 0.0, 1.1]),
    (Sphere(), [0.0, 1.0]),
    (Sphere(), [np.nan, 0.0, 1.0]),
    (SO3(), [1.0, 0.1, 0.0, 0.0]),
    (SPD(2), -np.eye(2)),
], ids=["sphere-norm", "sphere-shape", "sphere-nan", "so3-quat", "spd-indefinite"])
def test_end_point_off_manifold_raises(m, bad):
    demos = [m.random_point(np.random.default_rng(1), size=5)]
    with pytest.raises(ValueError, match="end point"):
        fit_curve(m, demos, 2, end=bad)


def test_end_bad_keyword_raises():
    demos = [Sphere().random_point(np.random.default_rng(1), size=5)]
    with pytest.raises(ValueError, match="'mean'"):
        fit_curve(Sphere(), demos, 2, end="median")


# -- Gauss–Newton vs exact Hessian -----------------------------------------------------------------
def _assert_same_optimum(gn, ex):
    assert gn.info["status"] in SUCCESS and ex.info["status"] in SUCCESS
    f_gn, f_ex = gn.info["objective"], ex.info["objective"]
    assert abs(f_gn - f_ex) <= FIT_TOL["hessian_rel"] * abs(f_ex), (f_gn, f_ex)
    M = gn.manifold
    # Not derived: IPOPT stops at a scaled ‖∇f‖∞ ≤ tol = 1e-10 (problems/curve_fit.py; 1e-8 at
    # "Solved_To_Acceptable_Level"), which bounds the parameters only through the smallest
    # eigenvalue of the objective's Hessian, not computed here. A sanity level: measured ≈ 1e-13
    # (the objectives agree to FIT_TOL['hessian_rel'] above, the derived check)
    assert float(np.max(M.dist(gn(PHASES), ex(PHASES)))) < 1e-5


def test_gauss_newton_matches_exact_hessian_lasa(lasa_angle):
    demos, gn = lasa_angle
    ex = fit_curve(Sphere(), demos, J_FIT, end="mean", hessian="exact")
    _assert_same_optimum(gn, ex)


def test_gauss_newton_matches_exact_hessian_so3(noisy):
    demos, _, gn = noisy(SO3())
    ex = fit_curve(SO3(), demos, J_FIT, hessian="exact")
    _assert_same_optimum(gn, ex)


def test_unknown_hessian_raises():
    demos = [Sphere().random_point(np.random.default_rng(1), size=5)]
    with pytest.raises(ValueError, match="hessian"):
        fit_curve(Sphere(), demos, 2, hessian="bfgs", compile=False)


# -- compiled vs virtual machine -----------------------------------------------------------------
@fit_manifolds
def test_compiled_matches_vm(m, noisy):
    demos, _, compiled = noisy(m)
    vm = fit_curve(m, demos, J_FIT, compile=False)
    assert vm.info["status"] in SUCCESS
    np.testing.assert_allclose(vm.to_vector(), compiled.to_vector(), rtol=0,
                               atol=FIT_TOL["compiled"])
    assert vm.info["iterations"] == compiled.info["iterations"]


# -- quaternion signs ----------------------------------------------------------------------------
@pytest.mark.parametrize("m", [SO3(), SE3(length_scale=0.5)], ids=manifold_id)
def test_quaternion_sign_flips_do_not_matter(m, noisy):
    demos, _, ref = noisy(m)
    rng = np.random.default_rng(seed_of("flip", m.name))
    flipped = []
    for k, d in enumerate(demos):
        d = np.array(d)
        flip = rng.random(d.shape[0]) < 0.3
        flip[0] = k % 2 == 1                 # odd demos also start with the other sign
        if k == 2:
            flip[:] = True                   # and one demo is negated entirely
        d[flip, :4] *= -1.0
        flipped.append(d)
    assert any(np.any(np.sum(d[1:, :4] * d[:-1, :4], axis=1) < 0) for d in flipped)
    # validation makes every demo sign-continuous (q_i · q_{i+1} ≥ 0)
    checked, _ = validate_demos(m, flipped)
    for d in checked:
        assert np.all(np.sum(d[1:, :4] * d[:-1, :4], axis=1) >= 0)
    curve = fit_curve(m, flipped, J_FIT)
    assert curve.info["status"] in SUCCESS
    f, f_ref = curve.info["objective"], ref.info["objective"]
    assert abs(f - f_ref) <= FIT_TOL["sign"] * f_ref, (f, f_ref)
    assert abs(curve.info["residual_mean"] - ref.info["residual_mean"]) <= FIT_TOL["sign"]
    # the same curve up to the sign of the quaternions
    assert float(np.max(m.dist(curve(PHASES), ref(PHASES)))) < FIT_TOL["sign"]
    a, b = curve(PHASES), ref(PHASES)
    q_err = np.minimum(np.abs(a[:, :4] - b[:, :4]).max(1), np.abs(a[:, :4] + b[:, :4]).max(1))
    assert q_err.max() < FIT_TOL["sign"]
    np.testing.assert_allclose(a[:, 4:], b[:, 4:], rtol=0, atol=FIT_TOL["sign"])


# -- bad input -----------------------------------------------------------------------------------
def _sphere_demos(n=(30, 30, 30)):
    rng = np.random.default_rng(11)
    return [Sphere().random_point(rng, size=k) for k in n]


def _with(demos, k, i, value):
    demos = [np.array(d) for d in demos]
    demos[k][i] = value
    return demos


def _so3_demos():
    rng = np.random.default_rng(12)
    return [SO3().random_point(rng, size=20) for _ in range(2)]


P = pytest.param
BAD_INPUT = [
    # (manifold, demos, fit_curve keywords, regex the message must match)
    P(Sphere(), [], {}, r"no demonstrations.*K = 0", id="K=0"),
    P(Sphere(), None, {}, r"K = 0", id="None"),
    P(Sphere(), _sphere_demos((30, 2, 30)), {}, r"demo 1 has 2 samples", id="2-samples"),
    P(Sphere(), _with(_sphere_demos(), 1, 5, [np.nan, 0.0, 1.0]), {},
      r"demo 1, sample 5 is not finite", id="nan"),
    P(Sphere(), _with(_sphere_demos(), 2, 17, [0.0, np.inf, 0.0]), {},
      r"demo 2, sample 17 is not finite", id="inf"),
    P(Sphere(), _with(_sphere_demos(), 0, 3, [0.0, 0.0, 1.01]), {},
      r"demo 0, sample 3 is not on Sphere", id="off-sphere"),
    P(SO3(), _with(_so3_demos(), 1, 9, [1.0, 0.2, 0.0, 0.0]), {},
      r"demo 1, sample 9 is not on SO3.*not unit", id="so3-non-unit"),
    P(SE3(0.5), [np.concatenate([_so3_demos()[0] * 1.1, np.zeros((20, 3))], axis=1)], {},
      r"demo 0, sample 0 is not on SE3", id="se3-non-unit"),
    P(SPD(2), [np.stack([np.eye(2)] * 4 + [np.diag([1.0, -1.0])])], {},
      r"demo 0, sample 4 is not on SPD", id="spd-indefinite"),
    P(Sphere(), [np.ones((30, 2))], {}, r"demo 0 must have shape \(I, 3\)", id="shape"),
    P(Sphere(), _sphere_demos()[:1] + [np.ones((30, 3, 1))], {}, r"demo 1 must have shape",
      id="ndim"),
    P(Sphere(), [[["a", "b", "c"]] * 5], {}, r"demo 0 is not numeric", id="not-numeric"),
    P(Sphere(), _sphere_demos(), {"phases": [np.linspace(0, 1, 30)] * 2},
      r"2 phase arrays for 3 demos", id="phases-count"),
    P(Sphere(), _sphere_demos(), {"phases": [np.linspace(0, 1, n) for n in (30, 29, 30)]},
      r"phases of demo 1 have 29 entries for 30 samples", id="phases-length"),
    P(Sphere(), _sphere_demos(), {"phases": [np.linspace(0, 1, 30)] * 2 + [np.linspace(0, 1.2, 30)]},
      r"phases of demo 2 must be finite and within \[0, 1\]", id="phases-above-1"),
    P(Sphere(), _sphere_demos(), {"phases": [np.linspace(-0.1, 1, 30)] + [np.linspace(0, 1, 30)] * 2},
      r"phases of demo 0 must be", id="phases-below-0"),
    P(Sphere(), _sphere_demos(), {"phases": [np.r_[np.nan, np.linspace(0, 1, 29)]] * 3},
      r"phases of demo 0 must be finite", id="phases-nan"),
    P(Sphere(), _sphere_demos(), {"n_segments": 0}, r"n_segments must be ≥ 1", id="J=0"),
    P(Sphere(), _sphere_demos(), {"n_segments": -3}, r"n_segments", id="J<0"),
]


@pytest.mark.parametrize("m, demos, kwargs, match", BAD_INPUT)
def test_bad_input_raises_value_error(m, demos, kwargs, match):
    kwargs = {"n_segments": 2, "compile": False, **kwargs}
    with pytest.raises(ValueError, match=match):
        fit_curve(m, demos, **kwargs)


def test_nan_message_names_demo_and_sample():
    demos = _with(_sphere_demos(), 1, 5, [np.nan, 0.0, 1.0])
    with pytest.raises(ValueError) as exc:
        fit_curve(Sphere(), demos, 3)
    assert "demo 1" in str(exc.value) and "sample 5" in str(exc.value)


def test_single_array_is_one_demo():
    m = Euclidean(2)
    x = np.random.default_rng(3).normal(size=(40, 2))
    a = fit_curve(m, x, 2, compile=False)
    b = fit_curve(m, [x], 2, compile=False)
    assert np.array_equal(a.to_vector(), b.to_vector())


# -- IPOPT failure -------------------------------------------------------------------------------
def test_ipopt_failure_raises_fit_error(noisy):
    demos, _, ok = noisy(Sphere())
    assert ok.info["iterations"] > 1
    with pytest.raises(FitError) as exc:
        fit_curve(Sphere(), demos, J_FIT, ipopt_options={"ipopt.max_iter": 1})
    err = exc.value
    assert isinstance(err.status, str) and err.status not in SUCCESS, err.status
    assert err.status in str(err)
    assert isinstance(err.residual, float) and np.isfinite(err.residual) and err.residual > 0
    assert err.iterations == 1
    assert isinstance(err.curve, BezierCurve) and err.curve.info["status"] == err.status
    assert isinstance(err, RuntimeError)


# -- variable lengths and custom phases -------------------------------------------------------------
def test_variable_lengths_and_custom_phases():
    m = Sphere()
    _, truth = D.synthetic_demos(m, 1, 3, rng=seed_of("varlen"))
    demos, phases = [], []
    for n in (150, 200, 237):
        d, t = D.synthetic_demos(m, 1, n, noise=0.005, rng=seed_of("varlen", n),
                                 ground_truth=truth.curve, time_warp=0.3)
        demos.append(d[0])
        phases.append(t.phases[0])
    assert not np.allclose(phases[1], np.linspace(0, 1, 200), atol=1e-2)   # really warped
    curve = fit_curve(m, demos, J_FIT, phases=phases, compile=False)
    assert curve.info["status"] in SUCCESS and curve.info["n_samples"] == 150 + 200 + 237
    assert curve.info["residual_mean"] < 0.005 * 1.5
    err = np.asarray(m.dist(curve(PHASES), truth(PHASES)))
    assert err.max() < 0.01, err.max()
    # phases as plain lists, and default (uniform) phases, work too
    again = fit_curve(m, demos, J_FIT, phases=[p.tolist() for p in phases], compile=False)
    assert np.array_equal(again.to_vector(), curve.to_vector())
    uniform = fit_curve(m, demos, J_FIT, compile=False)
    assert uniform.info["status"] in SUCCESS
    # ignoring the time warp puts the curve elsewhere at a given phase
    err_uniform = np.asarray(m.dist(uniform(PHASES), truth(PHASES)))
    assert err_uniform.max() > 3 * err.max()


# -- sample slots: weight-0 padding shares one NLP between data sets of similar sizes ---------------
def test_sample_capacity_ladder():
    from cdsm_casadi.problems.curve_fit import sample_capacity
    assert sample_capacity(0) == 0
    for n in range(1, 5000):
        cap = sample_capacity(n)
        step = max(8, (1 << (n.bit_length() - 1)) // 16)
        assert n <= cap < n + step and cap % step == 0, (n, cap)
        assert cap - n <= max(7, n // 16), (n, cap)


@pytest.mark.parametrize("m", [Sphere(), SO3(), SPD(2)], ids=manifold_id)
def test_padded_slots_add_exact_zeros(m):
    """An NLP with more slots than samples (weight-0 padding) gives the unpadded NLP's objective,
    gradient and Gauss–Newton Hessian to the last bit, at random parameters; an empty segment
    and too many samples for the slots are handled."""
    from cdsm_casadi.curves.fitting import initial_guess
    from cdsm_casadi.problems.curve_fit import build_curve_fit_nlp
    rng = np.random.default_rng(3)
    demos, _ = D.synthetic_demos(m, 2, 20, noise=0.01, rng=rng, time_warp=0.0)
    X, S = validate_demos(m, demos, None)
    s, x = np.concatenate(S), np.concatenate(X)
    J = 4
    seg = np.minimum(np.floor(s * J).astype(int), J - 1)
    seg[seg == 2] = 1                                   # segment 2 holds no sample
    t = s * J - seg
    t_loc = [t[seg == j] for j in range(J)]
    x_loc = [x[seg == j] for j in range(J)]
    counts = [len(v) for v in t_loc]
    assert counts[2] == 0
    p0, frame0, z0 = initial_guess(m, X, S, J)
    exact = build_curve_fit_nlp(m, J, counts)
    padded = build_curve_fit_nlp(m, J, [c + k for c, k in zip(counts, (5, 1, 8, 13))])
    Pe, Pp = exact.pack(p0, frame0, None, t_loc, x_loc), padded.pack(p0, frame0, None, t_loc, x_loc)
    assert Pp.size > Pe.size
    for z in [z0] + [z0 + 0.1 * rng.standard_normal(z0.shape) for _ in range(3)]:
        for a, b in zip(exact.hess_gn(z, Pe), padded.hess_gn(z, Pp)):
            a, b = np.array(a), np.array(b)
            assert np.all(np.isfinite(b)) and np.array_equal(a, b)
        assert float(exact.fval(z, Pe)) == float(padded.fval(z, Pp))
    with pytest.raises(ValueError, match="segment 0 has"):
        exact.pack(p0, frame0, None, [np.r_[t_loc[0], 0.5]] + t_loc[1:],
                   [np.concatenate([x_loc[0], x_loc[0][:1]])] + x_loc[1:])


def test_similar_data_sets_share_one_compiled_nlp():
    """Two LASA shapes with different per-segment sample counts fit with one NLP (no second build)."""
    try:
        a, b = D.lasa_s2("Khamesh"), D.lasa_s2("Spoon")
    except ImportError as exc:
        pytest.skip(str(exc))
    first = fit_curve(Sphere(), a, J_FIT, end="mean", trim_rest=0.01)
    second = fit_curve(Sphere(), b, J_FIT, end="mean", trim_rest=0.01)
    assert first.info["n_samples"] != second.info["n_samples"]
    assert second.info["time_build"] == 0.0 and second.info["status"] in SUCCESS
