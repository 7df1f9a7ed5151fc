"""Human-aware timing and starts from rest (issue 24, items 2 and 3)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

import cdsm_casadi as cd
from cdsm_casadi.extensions.timing import HumanAwareTiming, SeparationMonitor, SeparationSettings, timed_rollout

SET = SeparationSettings(T_r=0.1, T_s=0.3, C=0.2, Z_d=0.05, Z_r=0.01)
DT = 0.005


def _allowed_by_hand(S, v_h):
    """ISO/TS 15066 5.5.4 solved for v_r, written out independently of the module."""
    num = S - max(v_h, 0.0) * (0.1 + 0.3) - (0.2 + 0.05 + 0.01)
    return max(num, 0.0) / (0.1 + 0.3 / 2)


def test_allowed_speed_is_the_separation_formula():
    mon = SeparationMonitor(SET)
    rng = np.random.default_rng(3)
    S, vh = rng.uniform(0, 3, 200), rng.uniform(-1, 2, 200)
    got = mon.allowed_speed(S, vh)
    want = np.array([_allowed_by_hand(a, b) for a, b in zip(S, vh)])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    # at the allowed speed the separation is exactly the protective one
    pos = want > 0
    np.testing.assert_allclose(mon.protective_separation(want[pos], vh[pos]), S[pos], rtol=1e-13)
    assert mon.stop_separation(1.6) == pytest.approx(1.6 * 0.4 + 0.26, rel=1e-15)
    with pytest.raises(ValueError, match="separation must be finite"):
        mon.allowed_speed(np.nan)
    with pytest.raises(ValueError, match="T_s"):
        SeparationSettings(T_s=-1.0)
    with pytest.raises(ValueError, match="stopping time"):
        HumanAwareTiming(SeparationMonitor(SET), accel=1.0)


def _scenario(timing, v_r=0.5, v_h=1.2, t_stop=1.5, t_leave=3.0, n=1000):
    """A robot moving at v_r (at σ = 1); a person walking at v_h toward it from 3 m, standing from
    t_stop to t_leave, then walking away: σ(t) and the separation S(t)."""
    t = np.arange(n) * DT
    S0 = 3.0
    S = np.where(t < t_stop, S0 - v_h * t, S0 - v_h * t_stop)
    S = np.where(t > t_leave, S - (-v_h) * 0 + v_h * (t - t_leave), S)
    vh = np.where(t < t_stop, v_h, np.where(t > t_leave, -v_h, 0.0))
    sig = np.array([timing.update(tk, Sk, v_r, vk) for tk, Sk, vk in zip(t, S, vh)])
    return t, S, vh, sig


def test_speed_limit_stop_and_c1_resume():
    timing = HumanAwareTiming(SeparationMonitor(SET))
    v_r = 0.5
    t, S, vh, sig = _scenario(timing, v_r)
    allowed = np.array([_allowed_by_hand(a, b) for a, b in zip(S, vh)])
    # the limit, at every tick, against the hand-written formula
    assert np.all(sig * v_r <= allowed + 1e-12)
    assert timing.clipped == 0           # a steady approach is met by the profile, never cut
    # the person stops at 3 − 1.2·1.5 = 1.2 m: with v_h = 0 there, S_stop = 0.26 m, so the
    # robot slows but need not stop; stop case: a person standing inside S_stop
    stop = HumanAwareTiming(SeparationMonitor(SET))
    S2 = np.concatenate([np.linspace(2.0, 0.2, 400), np.full(200, 0.2), np.linspace(0.2, 2.0, 400)])
    vh2 = np.concatenate([np.full(400, 1.8 / (400 * DT)), np.zeros(200), np.full(400, -1.8 / (400 * DT))])
    sig2 = np.array([stop.update(k * DT, a, v_r, b) for k, (a, b) in enumerate(zip(S2, vh2))])
    assert np.all(sig2[420:600] == 0.0)          # stopped at the protective separation
    assert sig2[-1] == 1.0                        # resumed
    allowed2 = np.array([_allowed_by_hand(a, b) for a, b in zip(S2, vh2)])
    assert np.all(sig2 * v_r <= allowed2 + 1e-12)
    # C¹: σ̇ by finite differences changes by at most a·dt a tick (no jump), in both scenarios
    for s in (sig, sig2):
        rate = np.diff(s) / DT
        assert np.abs(np.diff(rate)).max() <= timing.accel * DT * (1 + 1e-9) + 1e-12


def test_sudden_intrusion_is_cut_and_counted():
    timing = HumanAwareTiming(SeparationMonitor(SET))
    for k in range(20):
        timing.update(k * DT, 5.0, 0.5, 0.0)
    s = timing.update(20 * DT, 0.3, 0.5, 1.6)    # appears at 0.3 m: below S_stop
    assert s == 0.0 and timing.clipped == 1


def test_path_is_unchanged_only_its_timing():
    M = cd.Sphere()
    curve = cd.fit_curve(M, cd.datasets.lasa_s2("Angle"), 6, end="mean")
    ds = cd.CurveDS(curve)
    x0 = M.exp(curve(0.0), np.array([0.0, 0.15, 0.0]) - curve(0.0) * curve(0.0)[1] * 0.15)
    x0 = x0 / np.linalg.norm(x0)
    ref = ds.rollout(x0, 0.0005, 8000)            # the path, finely sampled
    timing = HumanAwareTiming(SeparationMonitor(SET))
    person = lambda t, x: (max(2.0 - 1.0 * t, 0.5) if t < 2.0 else 0.5 + (t - 2.0), 1.0 if t < 1.5 else (0.0 if t < 2.0 else -1.0))  # noqa: E731
    X, sig, _ = timed_rollout(ds, M.exp, x0, DT, 1600, timing, person, lambda x, v: float(np.linalg.norm(v)))
    assert sig.min() < 0.5 and sig[-1] == 1.0        # it did slow down, then resumed
    # every timed point lies on the reference path as closely as the untimed rollout with the
    # same step does (Euler's own path error at DT, ≈ 3e-3 here; σ ≤ 1 only shortens steps)
    seg_a, seg_b = ref[:-1], ref[1:]
    ab = seg_b - seg_a

    def off_path(P):
        d = []
        for x in P[::10]:
            u = np.clip(np.einsum("ij,ij->i", x - seg_a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
            d.append(np.min(np.linalg.norm(seg_a + u[:, None] * ab - x, axis=1)))
        return max(d)
    base = off_path(ds.rollout(x0, DT, 1600))
    assert off_path(X) <= base + 1e-4, (off_path(X), base)
    assert M.dist(X[-1], curve.end_point) < 0.05


def test_start_from_rest_leaves_at_the_demos_pace():
    """The example recordings (minimum-jerk demos, data/se3_reach/README.md): from the demos'
    mean start at rest, the DS reaches phase 0.05 when the min-jerk demo of the mean duration
    does, from its formula (not from the data): t = T (τ₁ + 0.05 (1 − τ₁)), τ₁ where the
    min-jerk profile has covered the trim's 1 %; the default timing is ≥ 0.3 s late."""
    from cdsm_casadi.curves.fitting import karcher_mean
    from cdsm_casadi.frontends.recordings import example_recordings, manifold_for, read_recordings
    from cdsm_casadi.frontends.skill import auto_length_scale
    rec = read_recordings([example_recordings()], "SE3")
    M = manifold_for("SE3", auto_length_scale(rec.demos))
    T = 2.2                                       # (2.0 + 2.2 + 2.4) / 3 s, the README's durations
    assert np.mean(rec.durations) == pytest.approx(T)
    mj = lambda u: 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5  # noqa: E731
    tau1 = brentq(lambda u: mj(u) - 0.01, 0, 1)
    t_demo = T * (tau1 + 0.05 * (1 - tau1))       # 0.331 s
    x0 = karcher_mean(M, np.stack([d[0] for d in rec.demos]))
    out = {}
    for key, timing, ext in (("default", True, None), ("pace", "pace", 0.35)):
        curve = cd.fit_curve(M, rec.demos, 8, phases=rec.phases, end="mean", timing=timing)
        ds = cd.CurveDS(curve, duration=T, extension=ext)
        Y = ds.rollout(x0, 0.01, 300)
        sig = ds.evaluate(Y)["sigma"]
        out[key] = 0.01 * int(np.argmax(sig >= 0.05))
    # tolerance: one tick (0.01 s) + the noise-driven trim (demos move at 1.5 mm noise: ±0.03 s)
    assert abs(out["pace"] - t_demo) <= 0.04, (out, t_demo)
    assert out["default"] - t_demo >= 0.3, (out, t_demo)
    with pytest.raises(ValueError, match="timing must be"):
        cd.fit_curve(M, rec.demos, 8, timing="fast")
