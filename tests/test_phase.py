"""Phase modulation: the phase curve, the speed-limit NLP (checked independently by central
differences of the re-timed path), infeasible requests, and the DS with a phase layer."""
from __future__ import annotations

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.phase import PhaseCurve, PhaseInfeasible, fit_phase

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
    np.testing.assert_allclose(ph(t), t / 2.0, atol=1e-15)
    np.testing.assert_allclose(ph.rate(t), 0.5, atol=1e-14)
    rng = np.random.default_rng(0)
    w3 = rng.uniform(0.5, 1.5, 8)
    w3 /= w3.sum()
    w2 = [0.3 * w3[0]]
    for j in range(7):
        w2.append(w3[j] - w2[j])
    ph = PhaseCurve(np.array(w2), w3, 1.7)
    s = np.linspace(0, 1, 501)
    np.testing.assert_allclose(ph(ph.time_of(s)), s, atol=1e-13)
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
    length = np.trapezoid(M.norm(curve(np.linspace(0, 1, 4001)), curve.velocity(np.linspace(0, 1, 4001))),
                          np.linspace(0, 1, 4001))
    assert ph.T >= length / V_MAX * (1 - 1e-9)       # no path is faster than the limit all along
    # the spatial curve is untouched: the same projection with and without the phase layer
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
    assert pa.T >= ph.T * (1 - 1e-9)                 # limiting acceleration costs time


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
    assert np.max(np.abs(ds(curve.end_point))) < 1e-12
    rng = np.random.default_rng(3)
    s = rng.uniform(0.05, 0.95, 20)
    base = curve(s)
    x = M.exp(base, np.stack([M.to_tangent(b, rng.normal(size=3) * 0.05) for b in base]))
    e = ds.evaluate(x)
    prop = M.transport(e["pi"], x, curve.velocity(e["s"]))
    conv = M.log(x, e["pi"])
    ip = np.abs(np.sum(prop * conv, axis=1)) / (np.linalg.norm(prop, axis=1) * np.linalg.norm(conv, axis=1))
    assert ip.max() < 1e-7
    # propagation = plain DS's propagation × ds/dt of the phase curve
    f_plain, f_phase = cd.CurveDS(curve, phase=None)(x), ds(x)   # the uniform rate 1/T
    rate = ph.rate_at_phase(e["s"])
    np.testing.assert_allclose(f_phase - 3.0 * conv, rate[:, None] * (f_plain - 3.0 * conv), atol=1e-9)
    X = ds.rollout(M.random_point(rng, 6), 0.01, 1500)
    assert np.all(M.dist(X[:, -1], curve.end_point[None]) < 1e-2)


def test_phase_layer_code_generates(lasa, tmp_path):
    M, demos, curve, ph = lasa
    ds = cd.CurveDS(curve, phase=ph)
    ev = ds.generate(tmp_path, name="phased", flags=("-O1",), werror=True)
    x = M.random_point(np.random.default_rng(5), 20)
    np.testing.assert_allclose(ev.f_batch(x), ds(x), rtol=0, atol=1e-12)
    ph2 = fit_phase(curve, v_max=2.0)
    ev.set_curve(curve, phase=ph2)
    np.testing.assert_allclose(ev.f_batch(x), cd.CurveDS(curve, phase=ph2)(x), rtol=0, atol=1e-12)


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
