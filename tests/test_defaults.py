"""Issue 13: the defaults converge on demonstrations that start and end at rest.

``fit_curve`` trims each demo's rest at the start (no hook in the first segment) and keeps the
demos' timing as the curve's ``timing``; ``CurveDS`` runs that timing as its phase layer. The
checks use only default arguments (``n_segments=6, end="mean"`` and the paper's gains), the
benchmark's own protocol for LASA, and files in the PUMA / LieFlows S² text format.
"""
from __future__ import annotations

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.frontends.bench import lasa_s2 as bench
from cdsm_casadi.evaluators.evaluator import load_evaluator
from cdsm_casadi.curves.fitting import _timing_design
from cdsm_casadi.curves.fitting import fit_timing

M = cd.Sphere()
GAINS = dict(k_tc=1.0, k_nc=3.0, k_g=8.0)
EPS = float(np.finfo(float).eps)


def test_fit_timing_recovers_a_known_phase_curve():
    """Samples of a PhaseCurve with rates above the floor come back (least squares is exact)."""
    J = 4
    r = np.array([0.2, 1.2, 1.5, 0.9, 0.7])       # σ' at the knots; σ' linear per segment
    r = r / (np.sum(r[:-1] + r[1:]) / (2 * J))    # σ(1) = 1
    true = cd.PhaseCurve(r[:-1] / (2 * J), (r[:-1] + r[1:]) / (2 * J), 1.0)
    assert true.knots[-1] == pytest.approx(1.0)
    knots = np.arange(1, J) / J                   # C¹: the rate is continuous at the joints
    # σ' is linear per segment with slope J·Δr: 1e-12 before a knot it differs by ≤ 1e-12·J·max|Δr|
    # (the ratio to it is ≈ 1 by design; 2×: knots − 1e-12 is 1e-12 only to an ulp of the knot),
    # plus the rounding of J(2(1 − 2u)w₂ + 2u w₃) (cancels at u = 1: ≈ 8 ε · max r). A jump, i.e.
    # a C¹ break, would be of the size of the rates' differences, 1e-12 times more
    step = 2e-12 * J * np.abs(np.diff(r)).max() + 8 * EPS * r.max()
    np.testing.assert_allclose(true.rate(knots - 1e-12), true.rate(knots), rtol=0, atol=step)
    tau = np.linspace(0.0, 1.0, 400)
    ph = fit_timing(tau, true(tau), n_segments=4, min_rate=0.1)
    # data from the model class with every rate above the floor: fit_timing's least squares has
    # the true rates as its exact solution, perturbed only by its 1e-12·I ridge on AᵀA (≤ 1e-12·
    # ‖r‖/λ_min(AᵀA)) and by the backward-stable solve of [R; W e] (≈ κ·ε·‖r‖, κ ≈ 7e4 from the
    # σ(1) row of weight W = 1e3 √n; 8× for the Cholesky and normal equations). The rates and σ
    # (a combination of the rates with non-negative weights summing to τ ≤ 1) are both within it.
    A = _timing_design(tau, J)
    R = np.linalg.cholesky(A.T @ A + 1e-12 * np.eye(J + 1)).T
    W = 1e3 * np.sqrt(tau.size)
    kappa = np.linalg.cond(np.vstack([R, W * _timing_design(np.ones(1), J)]))
    lam = np.linalg.eigvalsh(A.T @ A).min()
    bound_r = (1e-12 / lam + 8 * kappa * EPS) * np.linalg.norm(r)     # ≈ 3e-10
    np.testing.assert_allclose(ph(tau), true(tau), rtol=0, atol=bound_r)
    np.testing.assert_allclose(ph.rate(tau), true.rate(tau), rtol=0, atol=bound_r)


def test_fit_timing_rate_floor_and_end():
    """A timing that rests for a third of the time: σ(1) = 1, σ' ≥ the floor, monotone."""
    tau = np.linspace(0.0, 1.0, 300)
    s = np.clip((tau - 1 / 3) * 1.5, 0.0, 1.0)
    ph = fit_timing(tau, s, n_segments=10, min_rate=0.3)
    t = np.linspace(0.0, 1.0, 2001)
    # σ(1) = e·r = 1 by construction (fit_timing rescales the rates' excess over the floor), to
    # the rounding of that J + 1 term dot product and of the knots' cumulative sum of J = 10
    # terms ≤ 1 (w₃ⱼ = (rⱼ + rⱼ₊₁)/2J): ≤ 4(J + 1) ε
    assert ph(1.0) == pytest.approx(1.0, abs=4 * (10 + 1) * EPS)
    # every knot rate ≥ min_rate exactly (min_rate + a non-negative excess); between and at the
    # knots σ' = J(2(1 − 2u)w₂ + 2u w₃) is evaluated with a cancellation at u = 1: ≈ 8 ε · max σ'
    rate = ph.rate(t)
    assert rate.min() >= 0.3 - 8 * EPS * rate.max(), rate.min() - 0.3
    assert np.all(np.diff(ph(t)) > 0)
    # timings whose least squares puts rates on the floor: dividing the rates by e·x (= 1 to
    # ~1e-6) left them up to 1.7e-9 below min_rate; the floor now holds to rounding
    rng = np.random.default_rng(0)
    for _ in range(5):
        tk = np.r_[0.0, np.sort(rng.uniform(0, 1, 198)), 1.0]
        pk = fit_timing(tk, np.clip((tk - 0.4) * 2, 0, 1) ** 2, n_segments=8, min_rate=0.3)
        rate = pk.rate(t)
        assert rate.min() >= 0.3 - 8 * EPS * rate.max(), rate.min() - 0.3
        assert pk(1.0) == pytest.approx(1.0, abs=4 * (8 + 1) * EPS)
    for bad in (dict(min_rate=0.0), dict(min_rate=1.0)):
        with pytest.raises(ValueError, match="min_rate"):
            fit_timing(tau, s, **bad)
    with pytest.raises(ValueError, match="τ"):
        fit_timing(tau * 2, s)


def test_default_fit_keeps_timing_and_saves_it(tmp_path):
    demos = cd.datasets.lasa_s2("JShape")
    curve = cd.fit_curve(M, demos, 6, end="mean")
    assert curve.timing is not None
    # the demos rest at the start: the timing starts at its floor and averages 1
    assert curve.timing.rate(0.0) == pytest.approx(0.35 * 1.0, rel=1e-6)
    path = curve.save(tmp_path / "c.json")
    back = cd.BezierCurve.load(path)
    np.testing.assert_array_equal(back.timing.to_vector(), curve.timing.to_vector())
    ds = cd.CurveDS(back, **GAINS)
    assert ds.phase_curve is not None and ds.layout.phase_segments == curve.timing.n_segments
    assert cd.CurveDS(back, phase=None, **GAINS).layout.phase_segments == 0
    # duration stretches the demos' timing
    slow = cd.CurveDS(back, duration=2.0, **GAINS)
    assert slow.phase_curve.T == 2.0
    # no trim: no timing (the paper's fit), so the paper's DS
    assert cd.fit_curve(M, demos, 6, end="mean", trim_rest=0).timing is None
    assert cd.fit_curve(M, demos, 6, end="mean", timing=False).timing is None


def test_uniform_demos_get_no_timing():
    """Demos that move from their first sample keep no phase layer (the DS is the paper's)."""
    t = np.linspace(0.0, 1.0, 200)[:, None]
    demos = [M.exp(np.array([0.0, 0.0, 1.0]), np.hstack([0.8 * (1 - t) + 0.01 * k, 0.3 * (1 - t), 0 * t]))
             for k in range(3)]
    curve = cd.fit_curve(M, demos, 4, end="mean")
    assert curve.timing is None
    assert cd.CurveDS(curve).layout.phase_segments == 0


def test_phase_layer_continuous_at_the_start():
    """The extension's rate ramp meets the timing's rate at s = 0: f is continuous there."""
    curve = cd.fit_curve(M, cd.datasets.lasa_s2("Angle"), 6, end="mean")
    ds = cd.CurveDS(curve, **GAINS)
    p0, v0 = curve(0.0), curve.velocity(0.0)
    # points along the geodesic through γ(0) in the direction of γ'(0), on both sides of s = 0
    u = v0 / np.linalg.norm(v0)
    eps = np.array([-1e-6, -1e-7, 1e-7, 1e-6])
    X = M.exp(np.broadcast_to(p0, (4, 3)), eps[:, None] * u)
    F = ds(X)
    assert np.abs(F[1] - F[2]).max() < 1e-4 * np.abs(F).max()
    assert ds.evaluate(X)["sigma"][0] < 0 < ds.evaluate(X)["sigma"][3]


@pytest.mark.slow
def test_lasa_all_shapes_converge_with_defaults():
    """``cdsm bench lasa-s2``'s random starts and its 9 extra draws, on all 26 shapes, default
    arguments only: success 1.0 everywhere; and the time-aligned trajectory distance no worse
    than the untrimmed fit's (issue 13: ≤ 0.077 over the 26 shapes)."""
    names = cd.datasets.lasa_s2_names()
    assert len(names) == 26
    rng = np.random.default_rng(0)           # the bench's default seed, drawn shape after shape
    rows = []
    for i, name in enumerate(names):
        draws = [np.random.default_rng([0, 1 + k, i]) for k in range(bench.EXTRA_DRAWS)]
        r = bench.run_shape(name, 6, rng, None, 0, None, draws, timing_repeats=1)
        rows.append(r)
        assert r["success"] == 1.0, (name, r["final_dist_max"])
        assert min(r["success_draws"]) == 1.0, (name, r["success_draws"])
    aligned = np.mean([r["traj_time_aligned"] for r in rows])
    assert aligned <= 0.077, aligned


def _unimodal_s2_files(folder, n_files=20, stride=5):
    """Rest-started S² demos in the PUMA / LieFlows text format: 20 LASA shapes, each scaled to
    its own extent (not the LASA map of :func:`cdsm_casadi.frontends.datasets.lasa_s2`), every 5th sample
    (their files hold fewer samples than LASA's 1000), written by ``save_s2_txt``."""
    paths = []
    for name in cd.datasets.lasa_s2_names()[:n_files]:
        pos, _ = cd.datasets.lasa_2d(name)
        allp = np.concatenate(pos)
        scale = 1.2 / np.abs(allp).max()
        demos = []
        for p in pos:
            p = np.vstack([p[::stride], p[-1:]])     # keep the goal sample
            v = np.hstack([scale * p, np.zeros((p.shape[0], 1))])
            demos.append(M.exp(np.broadcast_to(np.array([0.0, 0.0, 1.0]), v.shape), v))
        path = folder / f"{name}.txt"
        cd.datasets.save_s2_txt(path, demos, dt=0.01 * stride)
        paths.append(path)
    return paths


@pytest.mark.slow
def test_s2_text_files_converge_with_defaults(tmp_path):
    goal = np.array([0.0, 0.0, 1.0])
    for path in _unimodal_s2_files(tmp_path):
        demos = cd.datasets.load_s2_txt(path)
        curve = cd.fit_curve(M, demos, 6, end="mean")
        assert curve.timing is not None, path.name
        ds = cd.CurveDS(curve, **GAINS)
        X0 = np.stack([d[0] for d in demos])
        for seed in range(10):
            r = np.random.default_rng([seed, 7])
            delta = r.uniform(-1.0, 1.0, size=(len(demos), 2))
            Xr = M.exp(goal, M.log(goal, X0) + np.c_[delta, np.zeros(len(demos))])
            R = ds.rollout(Xr, 0.01, 200)
            final = M.dist(R[:, -1], curve.end_point)
            assert final.max() <= 0.2, (path.name, seed, final.max())


@pytest.mark.parametrize("compiled", [True, False], ids=["ctypes", "fallback"])
def test_generated_evaluator_follows_a_new_curves_timing(tmp_path, compiled):
    """The documented flow (docs/timing.md): a default DS generated, then ``set_curve`` with another fitted curve:
    the evaluator runs that curve's own timing (as ``CurveDS(new)`` does); a speed-limit phase
    given explicitly is kept instead."""
    import warnings

    from cdsm_casadi.execution import codegen
    angle = cd.fit_curve(M, cd.datasets.lasa_s2("Angle"), 6, end="mean")
    sine = cd.fit_curve(M, cd.datasets.lasa_s2("Sine"), 6, end="mean")
    ds = cd.CurveDS(angle, duration=1.5, **GAINS)
    codegen.generate(ds, tmp_path, name="timing_follow", flags=("-O1",), compile=compiled)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the fallback warns that it falls back
        ev = load_evaluator(tmp_path)
    x = M.exp(np.broadcast_to(sine(0.3), (5, 3)), 0.05 * np.random.default_rng(0).normal(size=(5, 3)) *
              np.array([1.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    np.testing.assert_allclose(ev.f_batch(x), ds(x), rtol=0, atol=1e-12)
    ev.set_curve(sine)
    np.testing.assert_allclose(ev.f_batch(x), cd.CurveDS(sine, duration=1.5, **GAINS)(x), rtol=0, atol=1e-12)
    assert not np.allclose(ev.f_batch(x), cd.CurveDS(sine, phase=angle.timing.stretched(1.5), **GAINS)(x))
    # a curve without timing: uniform phase over the same duration
    plain = sine.with_timing(None)
    ev.set_curve(plain)
    uniform = cd.PhaseCurve.identity(sine.timing.n_segments, 1.5)
    np.testing.assert_allclose(ev.f_batch(x), cd.CurveDS(plain, phase=uniform, **GAINS)(x), rtol=0, atol=1e-12)


def test_set_curve_keeps_a_given_phase(tmp_path):
    from cdsm_casadi.execution import codegen
    angle = cd.fit_curve(M, cd.datasets.lasa_s2("Angle"), 6, end="mean")
    sine = cd.fit_curve(M, cd.datasets.lasa_s2("Sine"), 6, end="mean")
    limit = cd.PhaseCurve.identity(angle.timing.n_segments, 2.0)      # "given": not the curve's own
    ds = cd.CurveDS(angle, phase=limit, **GAINS)
    codegen.generate(ds, tmp_path, name="timing_keep", flags=("-O1",))
    ev = load_evaluator(tmp_path)
    ev.set_curve(sine)
    x = sine(np.array([0.2, 0.5, 0.8]))
    np.testing.assert_allclose(ev.f_batch(x), cd.CurveDS(sine, phase=limit, **GAINS)(x), rtol=0, atol=1e-12)
