"""PassiveController (cdsm_casadi.extensions.passive): passivity of F_ext ↦ ẋ, tried to break.

A point mass Λ ẍ = F + F_ext (Λ = m I) tracks a CurveDS in ℝ³ (and the translation of an SE(3)
pose), 1 kHz, the wrench and F_ext held over each tick and the motion integrated exactly in
between (x' = x + dt v + ½ dt² a, v' = v + dt a: exact for held forces, so the kinetic energy
changes by exactly (F + F_ext)ᵀ Δx). The energy the environment receives, R_k = −Σ_j F_ext,jᵀ Δx_j
(the exact work of the held F_ext), is checked at every tick against

    R_k + W_k ≤ W_0 + 1e-9   (hence R_k ≤ W_0 + 1e-9 while the tank s_k ≥ 0),

W_k = ½ m |v_k|² + λ1 V(x_k) + s_k, s_k the tank settled through tick k − 1. The tolerance: the
controller settles each tick's exact exchange (the hold error of the zero-order hold goes into
the tank), so no integrator error is left; 1e-9 J covers the rounding of ≈ 10⁴ sums of terms
≤ 0.1 J (10⁴ · 0.1 · 2.2e-16 ≈ 2e-13). The paper's law F = λ1 (f − ẋ) (no tank) breaks the
same bound in the opposing-force run, so the test can fail. A tank that starts empty can dip
below 0 by what the hold creates (O(dt²) a tick); that test bounds the dip by the a-priori
hold error Σ ½ λ1 k_NC |Δx|² + ½ dt² |a| (|D ẋ| + |drive|).

Environments stay within the loop's sampling assumption: each F_ext varies slowly against
1 kHz (the opposing force −F0 v / √(|v|² + v0²) has a low-speed gain F0/v0 with
(F0/v0) dt / m = 0.2 < 1): a force that reverses the velocity within one tick makes the held
damping inject energy, which the tank then records as a debt (level < 0); see the module.
"""
from __future__ import annotations

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi import SE3, Euclidean
from cdsm_casadi.curves.curve import BezierCurve, next_segment
from cdsm_casadi.extensions.passive import ISO_UPPER_ARM_ENERGY, PARAMS, compiled_step

DT = 1e-3
MASS = 2.0
LAM1, LAM2 = 90.0, 60.0
TANK_MAX, TANK_INIT = 1.0, 0.5


def _curve_r3(seed=4, scale=0.3):
    """A seeded C¹ composite Bézier curve in ℝ³ from the origin (as tests/test_ds.py's)."""
    M = Euclidean(3)
    rng = np.random.default_rng(seed)
    ps, w2s, w3s = [np.zeros(3)], [], []
    w2 = rng.normal(size=3) * 0.5 * scale
    for j in range(3):
        w3 = rng.normal(size=3) * scale + 1.5 * w2
        w2s.append(w2)
        w3s.append(w3)
        if j < 2:
            pn, w2 = next_segment(M, ps[j], w2, w3)
            ps.append(pn)
    return BezierCurve(M, np.array(ps), np.array(w2s), np.array(w3s))


@pytest.fixture(scope="module")
def ds_r3():
    return cd.CurveDS(_curve_r3(), k_tc=1.0, k_nc=3.0, k_g=8.0, duration=4.0)


@pytest.fixture(scope="module")
def ctl(ds_r3):
    return cd.PassiveController(ds_r3, LAM1, LAM2, TANK_MAX, TANK_INIT, inertia=MASS * np.eye(3))


# -- adversarial environments: F_ext(t, x, v, rng_state) held over the tick ------------------
def _opposing(F0=20.0, V0=0.05):
    def f(t, x, v, rng):
        sp = np.linalg.norm(v)
        return -F0 * v / np.sqrt(sp * sp + V0 * V0)     # always against the motion
    return f


def _resonant(A=15.0):
    w = np.sqrt(LAM1 * 3.0 / MASS)                    # the normal spring λ1 k_NC against the mass
    d = np.array([1.0, 0.0, 0.0])

    def f(t, x, v, rng):
        return A * np.sin(w * t) * d
    return f


def _random(scale=20.0, hold=0.05):
    state = {}

    def f(t, x, v, rng):
        k = int(t / hold)
        if state.get("k") != k:
            state["k"], state["F"] = k, rng.normal(size=3) * scale
        return state["F"]
    return f


def _stuck(K=1e4, c=20.0, t0=0.5, t1=2.5):
    held = {}

    def f(t, x, v, rng):
        if t0 <= t < t1:
            held.setdefault("x", x.copy())
            return -K * (x - held["x"]) - c * v
        return np.zeros(3)
    return f


ENVS = {"opposing": _opposing(), "resonant": _resonant(), "random": _random(), "stuck": _stuck(),
        "none": lambda t, x, v, rng: np.zeros(3)}


def simulate(ds, env, T=5.0, law="passive", ctl=None, seed=0, refit=None):
    """Run the loop; per-tick arrays: R (received by the environment), W (storage at the tick,
    the tank settled through the previous one), tank levels, κ, wrenches, points.
    ``refit = (t, ctl2)``: from t on the loop runs ``ctl2`` (the same law on another curve)
    with the same tank, as a re-fit to a moved arm does."""
    rng = np.random.default_rng(seed)
    x = ds.curve(np.array([0.0]))[0] + np.array([0.02, 0.0, 0.0])
    v = np.zeros(3)
    tank = TANK_INIT
    n = int(round(T / DT))
    R, W, level, hold, kappa = (np.zeros(n + 1) for _ in range(5))
    wrench, xs = np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
    for k in range(n + 1):
        if refit is not None and k * DT >= refit[0]:
            ctl = refit[1]
        if law == "passive":
            F, tank, info = ctl.step(x, v, DT, tank)
            V, s = tank.kappa * info.potential, tank.level
            held = np.linalg.norm(tank.vector[5:8]) + np.linalg.norm(tank.vector[8:11])   # |D ẋ|, |drive|
        else:                                          # the paper's F = D_c (f − ẋ), no tank
            f, fc, V = ctl.split(x)
            F, s = LAM1 * (f - v), TANK_INIT
            held = LAM1 * (np.linalg.norm(v) + np.linalg.norm(f - fc))
        W[k] = 0.5 * MASS * v @ v + LAM1 * V + s
        level[k], wrench[k], xs[k] = s, F, x
        kappa[k] = tank.kappa if law == "passive" else 1.0
        if k == n:
            break
        Fe = env(k * DT, x, v, rng)
        a = (F + Fe) / MASS
        dx = DT * v + 0.5 * DT * DT * a               # exact for the held forces
        R[k + 1] = R[k] - Fe @ dx                      # exact work of the held F_ext
        # what the hold can create in a tick, a priori (module docstring): the spring's
        # ½ λ1 k_NC |Δx|² (semiconcavity of d²) and ½ dt² |a| (|D ẋ| + |drive|)
        hold[k + 1] = hold[k] + 0.5 * LAM1 * ds.k_nc * dx @ dx + 0.5 * DT * DT * np.linalg.norm(a) * held
        x, v = x + dx, v + DT * a
    return {"R": R, "W": W, "tank": level, "kappa": kappa, "wrench": wrench, "x": xs, "W0": W[0], "hold": hold}


@pytest.mark.parametrize("env", ["opposing", "resonant", "random", "stuck"])
def test_passive_bound_every_instant(ds_r3, ctl, env):
    r = simulate(ds_r3, ENVS[env], ctl=ctl, seed=3)
    excess = r["R"] + r["W"] - r["W0"]
    assert excess.max() <= 1e-9, (env, excess.max(), int(excess.argmax()))
    assert r["tank"].min() >= 0.0, (env, r["tank"].min())
    assert r["R"].max() <= r["W0"] + 1e-9
    # continuity: no chattering of β, α, ρ. A tick moves the wrench by ≈ max(λ)·|Δv| plus the
    # drive's switch λ1 |f_r| Δρ, Δρ ≤ 1.5 |ΔE| / ΔE; a 20 N push at ≈ 1 m/s changes E by
    # ≤ 0.04 J a tick, ΔE = 0.3 J, |f_r| ≤ 0.9 m/s: ≤ 90 · 0.9 · 0.2 ≈ 16 N, + 2 N for |Δv|
    step = np.linalg.norm(np.diff(r["wrench"], axis=0), axis=1)
    assert step.max() < 20.0, (env, step.max())


def test_paper_law_breaks_the_bound(ds_r3, ctl):
    """Without the tank the DS drive keeps pushing against an opposing force: the environment
    receives far more than W0 (so the passive test above can fail)."""
    r = simulate(ds_r3, ENVS["opposing"], law="paper", ctl=ctl)
    assert (r["R"] - r["W0"]).max() > 1.0, r["R"].max()


def test_nominal_tracking_reaches_goal(ds_r3, ctl):
    r = simulate(ds_r3, ENVS["none"], T=8.0, ctl=ctl)
    goal = ds_r3.curve(np.array([1.0]))[0]
    assert np.linalg.norm(r["x"][-1] - goal) < 5e-3
    assert r["tank"].min() > 0.0
    assert np.abs(r["R"]).max() == 0.0 and (r["W"] - r["W0"]).max() <= 1e-9
    step = np.linalg.norm(np.diff(r["wrench"], axis=0), axis=1)
    assert step.max() < 2.0, step.max()


def test_stuck_release_speed_bounded(ds_r3, ctl):
    """After a 2 s hold the released mass never carries more than W0 + the work put in."""
    r = simulate(ds_r3, ENVS["stuck"], ctl=ctl)
    v = np.diff(r["x"], axis=0) / DT
    ke = 0.5 * MASS * (v * v).sum(1)
    i = int(2.5 / DT)
    assert ke[i:].max() <= r["W0"] - r["R"][i] + 1e-9


def test_energy_budget_scales_the_drive(ds_r3):
    """ρ → 0 as E → E_max: a budget below the stored energy stops the drive along the path."""
    tight = cd.PassiveController(ds_r3, LAM1, LAM2, 0.1, 0.1, inertia=MASS * np.eye(3), energy_max=0.3,
                                 energy_band=0.05)
    x = ds_r3.curve(np.array([0.3]))[0]
    f = ds_r3(x)
    _, _, lo = tight.step(x, 0.6 * f / np.linalg.norm(f), DT, 0.1)     # E > E_max
    _, _, hi = tight.step(x, np.zeros(3), DT, 0.0)                       # E ≪ E_max
    assert lo.energy > 0.3 and lo.rho == 0.0 and lo.alpha == 0.0
    assert hi.rho == 1.0
    assert ISO_UPPER_ARM_ENERGY == pytest.approx(1.5)


def test_empty_tank_draws_nothing(ds_r3, ctl):
    x = ds_r3.curve(np.array([0.3]))[0]
    f = ds_r3(x)
    F, tank, info = ctl.step(x, f, DT, 0.0)       # moving with f: z > 0 would drain
    assert info.beta == 0.0 and tank.level >= 0.0 and info.drawn == 0.0
    assert np.all(np.isfinite(F))


def test_zero_velocity_field_fallback(ds_r3, ctl):
    """At the goal f → 0: D falls back to λ2 smoothly, no NaN."""
    goal = ds_r3.curve(np.array([1.0]))[0]
    for v in (np.zeros(3), np.array([1e-9, 0, 0]), np.array([0.1, -0.2, 0.05])):
        F, tank, info = ctl.step(goal, v, DT, 0.2)
        assert np.all(np.isfinite(F)) and np.isfinite(tank.level)


@pytest.mark.parametrize("kw, msg", [
    (dict(lambda1=0.0), "lambda1"), (dict(lambda2=-1.0), "lambda2"), (dict(lambda1=float("nan")), "lambda1"),
    (dict(tank_max=float("inf")), "tank_max"), (dict(tank_init=-0.1), "tank_init"),
    (dict(tank_init=1.5), "tank_init"), (dict(energy_max=0.5), "below energy_max"),
])
def test_bad_gains_raise(ds_r3, kw, msg):
    args = dict(lambda1=LAM1, lambda2=LAM2, tank_max=TANK_MAX, tank_init=TANK_INIT)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        cd.PassiveController(ds_r3, **args)


def test_bad_states_raise(ds_r3, ctl):
    x = ds_r3.curve(np.array([0.3]))[0]
    with pytest.raises(ValueError, match="x must be finite"):
        ctl.step(np.array([np.nan, 0, 0]), np.zeros(3), DT, 0.1)
    with pytest.raises(ValueError, match="xdot"):
        ctl.step(x, np.array([0, np.inf, 0]), DT, 0.1)
    with pytest.raises(ValueError, match="xdot"):
        ctl.step(x, np.zeros(2), DT, 0.1)
    for dt in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="dt"):
            ctl.step(x, np.zeros(3), dt, 0.1)
    for s in (-1e-3, float("nan")):
        with pytest.raises(ValueError, match="tank"):
            ctl.step(x, np.zeros(3), DT, s)


def test_se3_translation(ds_r3):
    """The translation of an SE(3) pose (rotation fixed): the same law on the body twist (ω, v)
    gives no torque and the same bound under the opposing force."""
    M = SE3(length_scale=0.5)
    c3 = ds_r3.curve
    q0 = np.array([1.0, 0, 0, 0])
    pts = np.array([np.concatenate([q0, p]) for p in c3.base_points])
    z = np.zeros((c3.n_segments, 3))
    curve = BezierCurve(M, pts, np.hstack([z, c3.w2]), np.hstack([z, c3.w3]))
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, duration=4.0)
    ctl6 = cd.PassiveController(ds, LAM1, LAM2, TANK_MAX, TANK_INIT, inertia=MASS * np.eye(6))
    p, v = c3.base_points[0] + np.array([0.02, 0, 0]), np.zeros(3)
    env = _opposing()
    tank, R, W0 = TANK_INIT, 0.0, None
    for k in range(3001):
        F, tank, info = ctl6.step(np.concatenate([q0, p]), np.concatenate([np.zeros(3), v]), DT, tank)
        assert np.abs(F[:3]).max() < 1e-9
        W = 0.5 * MASS * v @ v + tank.kappa * LAM1 * info.potential + tank.level
        W0 = W if W0 is None else W0
        assert R + W <= W0 + 1e-9 and tank.level >= 0.0
        Fe = env(k * DT, p, v, None)
        a = (F[3:] + Fe) / MASS
        dx = DT * v + 0.5 * DT * DT * a
        R -= Fe @ dx
        p, v = p + dx, v + DT * a
    assert R > 0.1 * W0          # the environment did take energy: the bound was exercised


def test_generated_c_matches_python(ds_r3, ctl):
    """The compiled tick equals the Python one to 1e-12 (same formula, C doubles), along a
    trajectory (so the settling of the previous tick is exercised) and at the switches."""
    try:
        step_c = compiled_step(3)
    except cd.core.codegen_util.CompilerNotFoundError:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(7)
    G, Lam = ctl.metric, ctl.inertia
    rng_port = np.random.default_rng(8)
    kappas = []
    assert len(ctl.params) == len(PARAMS)
    x = ds_r3.curve(np.array([0.2]))[0]
    tank = 0.0
    for k in range(60):
        v = rng.normal(size=3) * 0.3
        x_prev = None if k == 0 else x
        x = ds_r3.curve(rng.uniform(0, 1, 1))[0] + rng.normal(size=3) * 0.05 if k % 10 == 0 else x + DT * v
        vec = cd.extensions.passive.TankState.fresh(0.0, 3).vector if k == 0 else tank.vector
        delta = np.zeros(3) if x_prev is None else x - x_prev
        port = 0.0 if k % 7 else float(rng_port.normal()) * 0.05      # ports: in, out, none
        F, tank_new, info = ctl.step(x, v, DT, tank, port=port)
        f, fc, V = ctl.split(x)
        kin = 0.5 * float(v @ Lam @ v)
        Fc, Tc, ic = (np.array(o).ravel() for o in step_c(v, f, fc, V, vec, delta, DT, G, kin, port, ctl.params))
        np.testing.assert_allclose(Fc, F, rtol=0, atol=1e-12 * max(1.0, np.abs(F).max()))
        np.testing.assert_allclose(Tc, tank_new.vector, rtol=0, atol=1e-12 * max(1.0, np.abs(Tc).max()))
        np.testing.assert_allclose(ic, [info.dissipated, info.drawn, info.alpha, info.beta, info.rho,
                                        info.energy, float(info.guard), info.settled, info.kappa],
                                   rtol=1e-12, atol=1e-12)
        tank = tank_new
        kappas.append(info.kappa)
    assert min(kappas) < 0.999, "a port's debt was paid from the spring (κ's branch exercised)"


def test_tick_rate_chatter_debt_is_reported(ds_r3, ctl):
    """Outside the sampling assumption: a Coulomb-like force that reverses the velocity within a
    tick (gain F0/v0 · dt / m = 10) makes the held damping inject energy. The balance stays
    exact, the injection shows as a tank debt, and the documented bound R ≤ W0 + debt holds."""
    r = simulate(ds_r3, _opposing(V0=1e-3), ctl=ctl, T=3.0)
    excess = r["R"] + r["W"] - r["W0"]
    assert excess.max() <= 1e-9
    debt = np.maximum(0.0, -np.minimum.accumulate(r["tank"]))
    assert np.all(r["R"] <= r["W0"] + debt + 1e-9)


@pytest.mark.parametrize("tank0", [0.0, TANK_MAX])
def test_tank_at_its_edges(ds_r3, tank0):
    """Start empty (β's switch from the first tick) or full (α's): bound and tank ≥ 0 hold."""
    ctl0 = cd.PassiveController(ds_r3, LAM1, LAM2, TANK_MAX, tank0, inertia=MASS * np.eye(3))
    global TANK_INIT
    saved, TANK_INIT = TANK_INIT, tank0
    try:
        for env in ("opposing", "random"):
            r = simulate(ds_r3, ENVS[env], ctl=ctl0, T=3.0, seed=5)
            assert (r["R"] + r["W"] - r["W0"]).max() <= 1e-9
            # an empty tank can dip by what the hold creates (O(dt²) a tick), never more
            assert np.all(r["tank"] >= -r["hold"] - 1e-12), (tank0, env, r["tank"].min())   # + rounding
            assert r["tank"].min() >= -1e-6
    finally:
        TANK_INIT = saved


def test_budget_active_run(ds_r3):
    """A budget the pushes exceed: ρ and α work during the run, the bound holds, and the
    energy never exceeds max(W0, E_max) plus the work the environment put in."""
    ctlb = cd.PassiveController(ds_r3, LAM1, LAM2, 0.4, 0.3, inertia=MASS * np.eye(3), energy_max=0.6,
                                energy_band=0.2)
    global TANK_INIT
    saved, TANK_INIT = TANK_INIT, 0.3
    try:
        r = simulate(ds_r3, _random(scale=20.0), ctl=ctlb, T=4.0, seed=11)
    finally:
        TANK_INIT = saved
    assert (r["R"] + r["W"] - r["W0"]).max() <= 1e-9
    assert r["tank"].min() >= 0.0
    work_in = np.maximum.accumulate(np.maximum(0.0, -r["R"]))
    assert np.all(r["W"] <= max(r["W0"], 0.6) + work_in + 1e-9)
    assert r["W"].max() > 0.4, "the budget's band was reached (the test exercised ρ, α)"


def test_threads_share_nothing(ds_r3, ctl):
    """Two threads stepping their own tanks get what one thread gets (no shared mutable state)."""
    import threading            # lazy: only this test

    rng = np.random.default_rng(2)
    xs = ds_r3.curve(rng.uniform(0, 1, 200)) + rng.normal(size=(200, 3)) * 0.03
    vs = rng.normal(size=(200, 3)) * 0.3

    def run(out):
        tank = 0.2
        for x, v in zip(xs, vs):
            F, tank, _ = ctl.step(x, v, DT, tank)
            out.append(np.concatenate([F, [tank.level]]))

    ref, outs = [], [[], []]
    run(ref)
    th = [threading.Thread(target=run, args=(o,)) for o in outs]
    for t in th:
        t.start()
    for t in th:
        t.join()
    for o in outs:
        np.testing.assert_array_equal(np.array(o), np.array(ref))


def _moved(ds, shift):
    """``ds``'s law on its curve translated by ``shift`` (a re-fit to a moved arm)."""
    c = ds.curve
    return cd.CurveDS(BezierCurve(c.manifold, c.base_points + shift, c.w2, c.w3), k_tc=ds.k_tc, k_nc=ds.k_nc,
                      k_g=ds.k_g, duration=ds.duration)


def test_refit_beyond_the_tank_is_paid_by_the_spring(ds_r3, ctl):
    """A re-fit that moves the curve 12 cm away at once (ΔV = λ1 ½ k_NC d² ≈ 1.9 J, above the
    tank's 0.5 J): the tank never goes below 0 (κ pays what the tank cannot), the bound
    R + W ≤ W0 holds across the re-fit (W continuous: the tank and spring pay ΔV), and the robot
    still reaches the moved curve's end with κ back at 1 (dissipation refills the tank)."""
    shift = np.array([0.0, 0.12, 0.0])
    moved = cd.PassiveController(_moved(ds_r3, shift), LAM1, LAM2, TANK_MAX, TANK_INIT, inertia=MASS * np.eye(3))
    r = simulate(ds_r3, ENVS["none"], ctl=ctl, T=9.0, refit=(1.0, moved))
    k = int(round(1.0 / DT))
    assert r["kappa"][k] < 0.9, "the re-fit's debt was paid from the spring"
    assert r["tank"].min() >= -1e-12
    assert (r["R"] + r["W"] - r["W0"]).max() <= 1e-9
    assert r["kappa"][-1] == 1.0
    goal = ds_r3.curve(np.array([1.0]))[0] + shift
    assert np.linalg.norm(r["x"][-1] - goal) < 0.01


@pytest.mark.parametrize("env", ["opposing", "random"])
def test_other_ports_are_charged(ds_r3, ctl, env):
    """A torque the law does not command (a null-space-like spring pulling towards a point,
    F_p = −k (x − x_p), held over the tick), reported as port = F_pᵀ Δx: the storage balance
    holds with it as with F_ext alone, and the tank never goes below 0."""
    rng = np.random.default_rng(9)
    x = ds_r3.curve(np.array([0.0]))[0] + np.array([0.02, 0.0, 0.0])
    xp = x + np.array([0.1, -0.1, 0.05])
    v, tank, port, R = np.zeros(3), TANK_INIT, 0.0, 0.0
    W0 = None
    for k in range(3000):
        F, tank, info = ctl.step(x, v, DT, tank, port=port)
        W = 0.5 * MASS * v @ v + tank.kappa * LAM1 * info.potential + tank.level
        W0 = W if W0 is None else W0
        assert R + W <= W0 + 1e-9
        assert tank.level >= -1e-12
        Fe, Fp = ENVS[env](k * DT, x, v, rng), -40.0 * (x - xp)
        a = (F + Fe + Fp) / MASS
        dx = DT * v + 0.5 * DT * DT * a
        R -= Fe @ dx
        port = float(Fp @ dx)
        x, v = x + dx, v + DT * a


def test_keywords_default_to_the_rigid_body(ds_r3, ctl):
    """kinetic = ½ ẋᵀ Λ ẋ and delta = x − x_prev passed explicitly give the defaults' tick."""
    rng = np.random.default_rng(1)
    x, tank_a, tank_b = ds_r3.curve(np.array([0.3]))[0], 0.2, 0.2
    for _ in range(20):
        v = rng.normal(size=3) * 0.2
        xp = x
        x = x + DT * v + rng.normal(size=3) * 1e-4
        Fa, tank_a, _ = ctl.step(x, v, DT, tank_a)
        d = None if not isinstance(tank_b, cd.extensions.passive.TankState) else x - xp
        Fb, tank_b, _ = ctl.step(x, v, DT, tank_b, kinetic=0.5 * MASS * float(v @ v), delta=d)
        np.testing.assert_allclose(Fb, Fa, rtol=0, atol=1e-13 * max(1.0, np.abs(Fa).max()))
        assert abs(tank_a.level - tank_b.level) <= 1e-15 * max(1.0, abs(tank_a.level)) + 1e-15
    with pytest.raises(ValueError, match="kinetic"):
        ctl.step(x, v, DT, tank_a, kinetic=-1.0)
    with pytest.raises(ValueError, match="port"):
        ctl.step(x, v, DT, tank_a, port=float("nan"))
    with pytest.raises(ValueError, match="delta"):
        ctl.step(x, v, DT, tank_a, delta=np.zeros(2))
