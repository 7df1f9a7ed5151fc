"""Phase modulation: the phase curve, the speed-limit NLP (checked independently by central
differences of the re-timed path), infeasible requests, and the DS with a phase layer."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import trapezoid   # numpy's own is np.trapz before 2.0, np.trapezoid after

import cdsm_casadi as cd
from cdsm_casadi.curves.phase import PhaseCurve, PhaseInfeasible, fit_phase

from conftest import PROJ_TOL, TOL, phase_resolution, reference_phase

V_MAX = 3.0
TOL_SPEED = 1e-6       # relative speed-limit violation allowed by the dense check


@pytest.fixture(scope="module")
def lasa():
    M = cd.Sphere()
    demos = cd.datasets.lasa_s2("Sine")
    curve = cd.fit_curve(M, demos, 6, end="mean", trim_rest=0.01)
    return M, demos, curve, fit_phase(curve, v_max=V_MAX)


def fd_speed(M, curve, ph, n=20001):
    """‖dx/dt‖ of x(t) = γ(γˢ(t)) by central differences of geodesic distances (independent of
    the velocity code)."""
    h = 1e-6 * ph.T
    t = np.linspace(h, ph.T - h, n)
    return t, M.dist(curve(ph(t - h)), curve(ph(t + h))) / (2 * h)


def test_phase_curve_basics():
    ph = PhaseCurve.identity(10, 2.0)
    t = np.linspace(0, 2.0, 101)
    # the identity phase: closed forms of t/T and 1/T, exact up to a few ulps (rtol=0: the
    # default rtol of 1e-7 would hide the bound)
    np.testing.assert_allclose(ph(t), t / 2.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ph.rate(t), 0.5, rtol=0, atol=1e-14)
    rng = np.random.default_rng(0)
    w3 = rng.uniform(0.5, 1.5, 8)
    w3 /= w3.sum()
    w2 = [0.3 * w3[0]]
    for j in range(7):
        w2.append(w3[j] - w2[j])
    ph = PhaseCurve(np.array(w2), w3, 1.7)
    s = np.linspace(0, 1, 501)
    # σ∘σ⁻¹ = id: the closed-form inverse (one quadratic per segment) is accurate to a few ulps
    # times the condition max σ'/min σ' (< 10 for these weights); 1e-13 is ≈ 500 ulps
    np.testing.assert_allclose(ph(ph.time_of(s)), s, rtol=0, atol=1e-13)
    assert ph(0.0) == 0.0 and ph(ph.T) == pytest.approx(1.0, abs=1e-15)
    for j in range(1, 8):   # C¹ at the joints, by one-sided differences
        tj, h = j / 8 * ph.T, 1e-7
        left = (ph(tj) - ph(tj - h)) / h
        right = (ph(tj + h) - ph(tj)) / h
        assert abs(left - right) < 1e-5 * abs(left)


def test_speed_limit_holds_densely_and_path_is_unchanged(lasa):
    M, demos, curve, ph = lasa
    assert ph.info["status"] == "Solve_Succeeded"
    t, v = fd_speed(M, curve, ph)
    assert v.max() <= V_MAX * (1 + TOL_SPEED), v.max()
    assert v.max() >= V_MAX * (1 - 1e-3)             # the limit is actually used (minimum time)
    assert ph.rate(np.linspace(0, ph.T, 5001)).min() > 0
    length = trapezoid(M.norm(curve(np.linspace(0, 1, 4001)), curve.velocity(np.linspace(0, 1, 4001))),
                          np.linspace(0, 1, 4001))
    # no path is faster than the limit all along (the margin is ≈ 13 % on this curve; 1e-9
    # only absorbs the trapezoid's O(h²) error on the length)
    assert ph.T >= length / V_MAX * (1 - 1e-9)
    # the spatial curve is untouched: the same projection with and without the phase layer
    # (the phase layer changes only the field: both graphs run the projection's operations in
    # the same order, so even its choice among iterates that tie to rounding is the same)
    x = M.exp(curve(np.linspace(0.05, 0.95, 9)), 0 * curve(np.linspace(0.05, 0.95, 9)))
    np.testing.assert_allclose(cd.CurveDS(curve, phase=ph).project(x), cd.CurveDS(curve).project(x), atol=1e-14)


def test_acceleration_limit_holds_at_the_collocation_points(lasa):
    """The optional tangential acceleration limit is imposed at the collocation points (the
    speed has kinks at the curve's joints, where its derivative jumps: no pointwise bound there)."""
    M, demos, curve, ph = lasa
    a_max = 20.0
    pa = fit_phase(curve, v_max=V_MAX, a_max=a_max)
    J, n = pa.n_segments, 12
    tau = ((np.arange(J)[:, None] + (np.arange(n) + 0.5)[None, :] / n) / J).ravel()
    h = 1e-5 * pa.T

    def speed(t):
        return M.dist(curve(pa(t - 1e-7 * pa.T)), curve(pa(t + 1e-7 * pa.T))) / (2e-7 * pa.T)

    acc = (speed(tau * pa.T + h) - speed(tau * pa.T - h)) / (2 * h)
    assert np.abs(acc).max() <= a_max * 1.01, np.abs(acc).max()
    assert pa.T >= ph.T * (1 - 1e-9)                 # limiting acceleration costs time (≈ 4×
                                                     # here; 1e-9 is far below IPOPT's tol on T)


def test_infeasible_requests_raise(lasa):
    M, demos, curve, ph = lasa
    with pytest.raises(PhaseInfeasible, match="positive"):
        fit_phase(curve, v_max=0.0)
    with pytest.raises(PhaseInfeasible, match="positive"):
        fit_phase(curve, v_max=-1.0)
    with pytest.raises(PhaseInfeasible, match="needs at least"):
        fit_phase(curve, v_max=V_MAX, T=0.5 * ph.T)
    with pytest.raises(ValueError):
        fit_phase(curve)


def test_fixed_duration_tracks_reference(lasa):
    M, demos, curve, ph = lasa
    T = 2.0 * ph.T
    pt = fit_phase(curve, v_max=V_MAX, T=T)
    assert pt.T == T
    t, v = fd_speed(M, curve, pt, 4001)
    assert v.max() <= V_MAX * (1 + TOL_SPEED)
    # uniform reference timing is tracked closely where the limit allows
    assert np.max(np.abs(pt(np.linspace(0, T, 201)) - np.linspace(0, 1, 201))) < 0.2


def test_ds_with_phase_layer_properties(lasa):
    M, demos, curve, ph = lasa
    ds = cd.CurveDS(curve, phase=ph)
    # the end point: the grid holds s = 1 exactly (distance 0), the Newton steps from there move
    # s by ≈ ε·|γ'|/φ'' and ζ(1) = 0, log_x x = 0: f vanishes to rounding
    assert np.max(np.abs(ds(curve.end_point))) < PROJ_TOL["rounding"]
    rng = np.random.default_rng(3)
    s = rng.uniform(0.05, 0.95, 20)
    base = curve(s)
    x = M.exp(base, np.stack([M.to_tangent(b, rng.normal(size=3) * 0.05) for b in base]))
    e = ds.evaluate(x)
    plain = cd.CurveDS(curve, phase=None)                  # the uniform rate 1/T
    ep = plain.evaluate(x)
    # the guaranteed quantity: the phase, against an independent projection (brentq on the
    # first-order condition), within the projection's resolution 2√(k ε |φ| / φ'') (conftest)
    s_ref = reference_phase(curve, x, e["s"])
    h = 1e-5
    phi = -np.sum(x * curve(s_ref), axis=1)                # S²: φ = −x·γ(s)
    phi_dd = -np.sum(x * (curve.velocity(s_ref + h) - curve.velocity(s_ref - h)), axis=1) / (2 * h)
    res = phase_resolution(np.abs(phi), phi_dd) + PROJ_TOL["reference"]   # σ_φ = |φ| ≈ 1
    for name, got in (("phase layer", e["s"]), ("plain", ep["s"])):
        err = np.abs(got - s_ref)
        assert np.all(err <= res), f"{name}: phase error / resolution {np.max(err / res):.3g} at {np.argmax(err / res)}"
    # propagation ⟂ convergence at π(x): to first order the residual of the orthogonality is
    # φ''·δs / (|γ'| sin d) (S²: dφ/ds = −x·γ' = −(sin d / d) ⟨log_π x, γ'⟩), with δs ≤ res
    prop = M.transport(e["pi"], x, curve.velocity(e["s"]))
    conv = M.log(x, e["pi"])
    ip = np.abs(np.sum(prop * conv, axis=1)) / (np.linalg.norm(prop, axis=1) * np.linalg.norm(conv, axis=1))
    speed, d = np.linalg.norm(curve.velocity(s_ref), axis=1), M.dist(x, curve(s_ref))
    ip_bound = 1.1 * phi_dd * res / (speed * np.sin(d)) + PROJ_TOL["rounding"]   # 1.1: second order
    assert np.all(ip <= ip_bound), f"orthogonality / bound {np.max(ip / ip_bound):.3g}"
    # propagation = plain DS's propagation × ds/dt of the phase curve, each at its own phase:
    # k_TC ζ(s) PT_{γ(s)→x} γ'(s) moves with s by at most L = |d/ds (ζ PT γ')| (central
    # differences at s_ref), and the two phases are each within res of s_ref
    rate = ph.rate_at_phase(e["s"])
    prop_phase = e["f"] - ds.k_nc * conv
    prop_plain = ep["f"] - plain.k_nc * M.log(x, ep["pi"])

    def field_prop(sv):
        return (1 - sv ** ds.k_g)[:, None] * M.transport(curve(sv), x, curve.velocity(sv))
    L = np.linalg.norm(field_prop(s_ref + h) - field_prop(s_ref - h), axis=1) / (2 * h)
    bound = ds.k_tc * rate * 1.1 * L * 2 * res + PROJ_TOL["rounding"]   # 1.1: L's variation over 2·res
    err = np.linalg.norm(prop_phase - rate[:, None] * prop_plain, axis=1)
    assert np.all(err <= bound), f"propagation / bound {np.max(err / bound):.3g}"
    # the rollout reaches the end point: 1500 steps of 0.01 (15 s; ph.T ≈ 1.5 s), 1e-2 is far
    # above any rounding and below the basin's size
    X = ds.rollout(M.random_point(rng, 6), 0.01, 1500)
    assert np.all(M.dist(X[:, -1], curve.end_point[None]) < 1e-2)


def test_phase_layer_code_generates(lasa, tmp_path):
    M, demos, curve, ph = lasa
    ds = cd.CurveDS(curve, phase=ph)
    ev = ds.generate(tmp_path, name="phased", flags=("-O1",), werror=True)
    x = M.random_point(np.random.default_rng(5), 20)
    # the same SX graph as ds(x), compiled as C: the same operations in the same order (no
    # multiply-add contraction with these flags), so the best-iterate choice is decided alike
    # and f agrees to rounding (bit for bit here)
    np.testing.assert_allclose(ev.f_batch(x), ds(x), rtol=0, atol=TOL["codegen"])
    ph2 = fit_phase(curve, v_max=2.0)
    ev.set_curve(curve, phase=ph2)
    np.testing.assert_allclose(ev.f_batch(x), cd.CurveDS(curve, phase=ph2)(x), rtol=0, atol=TOL["codegen"])


def test_phase_speed_limit_script(tmp_path):
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "problems" / "phase_speed_limit.py"
    spec = importlib.util.spec_from_file_location("phase_speed_limit", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--shape", "Angle", "--out", str(tmp_path)]) == 0
    png = tmp_path / "phase_speed_limit_Angle.png"
    assert png.exists() and png.stat().st_size > 10_000
