"""MultiCurveDS, fit_curves and group_demos (issue 14).

Oracles: the single-curve CurveDS of each curve (for "reproduces its own curve"), a hard
nearest-curve selection built here from those CurveDSs (for "continuous where the selection is
not"), the synthetic ground truth (goal and group labels), and geometry (distances to the goal).
Demos are small (3 per group, 60 samples) and the curves have 6 segments, so the compiled NLP
and DS libraries are the ones other tests build.
"""
from __future__ import annotations

import re
import sys

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi import SE3, SO3, Sphere
from cdsm_casadi.frontends.datasets import synthetic_demos

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_rollout import TOL_WARM  # noqa: E402  (warm vs full projection: its reason there)

S2 = Sphere()
#: the curves' end and start against the goal and the demos' first samples: fit_curves imposes
#: both by the parametrisation, not as constraints (problems/curve_fit.py: p₀ = p̄₀ the Karcher mean
#: of the group's first samples, here one sample; w₃,J−1 = log_{p_{J−1}} x*, so γ(1) = exp_p(log_p x*)
#: with x* the Karcher mean of ends that are all exactly GOAL), so IPOPT's tolerance does not enter:
#: the gap is the rounding of exp∘log and of de Casteljau's evaluation, bounded like every
#: exp∘log identity by TOL['identity'] = 1e-9 (measured ≤ 4.5e-16 under the default and Prescott
#: OpenBLAS kernels)
END_TOL = 1e-9
GOAL = np.array([0.0, 0.0, 1.0])
J = 6
N_DEMOS = 3
N_SAMPLES = 60


def _arc_truth(angle0: float, bend: float = 0.6, length: float = 1.2):
    """A curved path on S² into the north pole: x(s) = exp_g(r(s) (cos a(s), sin a(s), 0)),
    r = length (1 − s), a = angle0 + bend sin(πs)."""
    def curve(s):
        s = np.asarray(s, dtype=float)
        flat = s.reshape(-1)
        a = angle0 + bend * np.sin(np.pi * flat)
        r = length * (1.0 - flat)
        v = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=-1)
        x = S2.exp(np.broadcast_to(GOAL, v.shape), v)
        return x.reshape(s.shape + (3,))
    return curve


def _two_groups(manifold=S2, seeds=(1, 2)):
    """Two groups of N_DEMOS demos: on S², fans of paths into the pole from opposite sides
    (neighbours ≥ 0.014 rad apart up to phase 0.9); elsewhere around the default synthetic
    truth of two seeds (different random paths)."""
    demos, labels = [], []
    for g, seed in enumerate(seeds):
        if manifold == S2:     # a fan of three paths 0.12 rad apart in direction at the pole
            d = [synthetic_demos(S2, 1, N_SAMPLES, noise=0.005, rng=10 * seed + k,
                                 ground_truth=_arc_truth((0.0 if g == 0 else 0.9 * np.pi) + 0.12 * (k - 1)))[0][0]
                 for k in range(N_DEMOS)]
        else:
            d, _ = synthetic_demos(manifold, N_DEMOS, N_SAMPLES, noise=0.02, rng=seed, amplitude=0.8)
        demos += d
        labels += [g] * N_DEMOS
    return demos, labels


@pytest.fixture(scope="module")
def s2_setup():
    demos, labels = _two_groups()
    curves = cd.fit_curves(S2, demos, J, groups="each")
    mds = cd.MultiCurveDS(curves)
    # the curves, then the bundles' far curves, each with its short extension (curve_extension)
    assert mds.slot_extensions == [mds.curve_extension] * mds.n_slots
    singles = [cd.CurveDS(c, extension=mds.curve_extension) for c in mds.slots]
    return demos, labels, curves, mds, singles


def _ambient_f(ds, X):
    return np.asarray(ds(X), dtype=float).reshape(X.shape[0], -1)


# -- fit_curves ---------------------------------------------------------------------------------
def test_fit_curves_share_the_goal_and_start_at_their_demos(s2_setup):
    demos, _, curves, _, _ = s2_setup
    assert len(curves) == len(demos)
    for k, c in enumerate(curves):
        assert c.info["demos"] == [k]
        # every synthetic demo ends exactly at the pole: so does the Karcher mean of the ends
        assert S2.dist(c.end_point, GOAL) < END_TOL
        assert S2.dist(c(0.0), demos[k][0]) < END_TOL


def test_fit_curves_groups_auto_and_explicit():
    demos, labels = _two_groups()
    auto = cd.fit_curves(S2, demos, J, groups="auto")
    expect = [[k for k in range(len(demos)) if labels[k] == g] for g in (0, 1)]
    assert [c.info["demos"] for c in auto] == expect
    explicit = cd.fit_curves(S2, demos, J, groups=expect)
    for a, b in zip(auto, explicit):
        np.testing.assert_array_equal(a.to_vector(), b.to_vector())
    for c in auto:
        assert S2.dist(c.end_point, GOAL) < END_TOL


def test_fit_curves_adaptive_segments_takes_the_fewest_that_fit():
    """A gently bent path is fitted to the tolerance by the first count tried (4 segments)."""
    d, _ = synthetic_demos(S2, 1, N_SAMPLES, noise=0.0, rng=7, ground_truth=_arc_truth(0.3, bend=0.2))
    (c,) = cd.fit_curves(S2, d, "auto", segment_tol=5e-3)
    from cdsm_casadi.extensions.multi import AUTO_SEGMENTS
    assert c.n_segments == AUTO_SEGMENTS[0]
    # independent residual: distance of every demo sample to a dense sampling of the curve
    dense = c(np.linspace(0.0, 1.0, 4001))
    res = np.arccos(np.clip(d[0] @ dense.T, -1.0, 1.0).max(axis=1))
    assert res.mean() <= 5e-3
    with pytest.raises(ValueError, match="n_segments"):
        cd.fit_curves(S2, d, "many")


def test_fit_curves_progress_lines_only_when_asked(s2_setup, capsys):
    """fit_curves says what it fits and how long each fit took when asked: progress=True →
    stderr (nothing on stdout), a callable → its lines; quiet by default. The same curves."""
    demos = s2_setup[0][:2]
    quiet = cd.fit_curves(S2, demos, J, groups="each")
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    lines = []
    logged = cd.fit_curves(S2, demos, J, groups="each", progress=lines.append)
    assert capsys.readouterr() == ("", "")
    assert [ln.split(" on ")[0] for ln in lines if ln.endswith("…")] == ["fitting curve 1 of 2", "fitting curve 2 of 2"]
    assert sum(re.fullmatch(r"  done in \d+\.\d\d s", ln) is not None for ln in lines) == 2
    assert re.fullmatch(r"fitted 2 curve\(s\) in \d+\.\d\d s", lines[-1])
    assert lines[0].endswith(": 6 segments …") and re.search(r"to 1 demo\(s\), \d+ samples", lines[0])
    cd.fit_curves(S2, demos[:1], J, groups="each", progress=True)
    cap = capsys.readouterr()
    assert cap.out == ""
    err = cap.err.strip().split("\n")
    assert err[0].startswith("fit_curves: fitting curve 1 of 1 on Sphere(2)") and err[0].endswith("…")
    assert re.fullmatch(r"fit_curves:   done in \d+\.\d\d s", err[1]) and len(err) == 3
    for a, b in zip(quiet, logged):
        np.testing.assert_array_equal(a.to_vector(), b.to_vector())
    with pytest.raises(ValueError, match="progress must be"):
        cd.fit_curves(S2, demos, J, progress="loud")


def test_trim_trailing_rest_only_where_a_demo_rests():
    from cdsm_casadi.extensions.multi import trim_trailing_rest
    moving = _arc_truth(0.2)(np.linspace(0.0, 1.0, 100))
    np.testing.assert_array_equal(trim_trailing_rest(S2, moving, 0.01), moving)
    # the same path slowing down: its last 1 % of path over its last 30 samples
    slow = np.concatenate([moving[:-1], _arc_truth(0.2)(1.0 - 0.0101 * np.linspace(1.0, 0.0, 30) ** 2)])
    out = trim_trailing_rest(S2, slow, 0.01)
    np.testing.assert_array_equal(out[-1], slow[-1])
    assert out.shape[0] < slow.shape[0] - 20
    cum = np.concatenate([[0.0], np.cumsum(S2.dist(slow[:-1], slow[1:]))])
    # every dropped sample lies within the last 1 % of the path
    assert cum[out.shape[0] - 1] >= 0.99 * cum[-1]       # the first dropped sample


# -- (a) near its own curve it is that curve's DS -----------------------------------------------
def test_reproduces_each_single_curve_ds_near_its_curve(s2_setup):
    _, _, curves, mds, singles = s2_setup
    rng = np.random.default_rng(0)
    s = np.linspace(0.05, 0.85, 12)
    for i, (c, single) in enumerate(zip(curves, singles)):
        on = c(s)
        f_single = _ambient_f(single, on)
        # the bound of the docstring, property (a): on curve i every other slot j (another
        # curve at d_j ≥ ρ, or a far curve) weighs ≤ (ε²/ρ²)^β e^{βλ(1 + 1/J)²} relative to it
        d_other = [S2.dist(on, o.project(on)) for k, o in enumerate(singles[:len(curves)]) if k != i]
        assert np.min(d_other) >= mds.reach
        all_f = np.stack([_ambient_f(o, on) for o in singles], axis=1)
        spread = np.max(np.linalg.norm(all_f - f_single[:, None], axis=2))
        bound = ((mds.eps ** 2 / mds.reach ** 2) ** mds.sharpness
                 * np.exp(mds.sharpness * mds.phase_weight * (1 + 1 / J) ** 2) * (len(singles) - 1) * spread)
        assert bound < 1e-4
        err = np.max(np.linalg.norm(_ambient_f(mds, on) - f_single, axis=1))
        assert err <= bound, (i, err, bound)
        # 1e-3 rad off the curve (the neighbours of the same group are ≥ 0.014 away)
        u = S2.to_tangent(on, rng.normal(size=on.shape))
        off = S2.exp(on, 1e-3 * u / np.linalg.norm(u, axis=1, keepdims=True))
        f_single = _ambient_f(single, off)
        err = np.linalg.norm(_ambient_f(mds, off) - f_single, axis=1)
        assert np.all(err <= 1e-3 * np.maximum(1.0, np.linalg.norm(f_single, axis=1))), err.max()


def test_far_groups_do_not_interfere(s2_setup):
    """A curve of the other group (≥ 1 rad away) has no say near a curve: to rounding."""
    _, labels, curves, mds, singles = s2_setup
    i = 0
    x = curves[i](np.linspace(0.1, 0.8, 8))
    w = mds.weights(x)
    other = [k for k in range(len(curves)) if labels[k] != labels[i]]
    # property (a): the other fan's curves are ≥ 0.19 rad away here (phases ≤ 0.8, where the fans
    # close in on the pole), so they weigh ≤ (ε/d)^{2β} e^{βλ(1+1/J)²} ≈ 7e-19 (measured 5.5e-19);
    # 1e-12 says "no say to rounding" (a weight that moves f by ≤ 1e-12·|f_j − f_i|)
    assert np.all(w[:, other] < 1e-12)


def test_far_curve_takes_over_away_from_its_bundle(s2_setup):
    """Each bundle's far curve (fitted to its curves) carries its bundle's weight where every
    curve of the bundle is farther than 3 √(ρ² + κ d_far²) (then each weighs ≤ 3^(−2β) of it),
    and none on the curves."""
    _, labels, curves, mds, singles = s2_setup
    assert mds.far_bundles == [[0, 1, 2], [3, 4, 5]]
    assert [c.info["far_of"] for c in mds.far_curves] == mds.far_bundles
    for b, far in enumerate(mds.far_curves):
        k = len(curves) + b
        # 0.25 rad beside the far curve's middle, away from the other fan
        on = far(np.linspace(0.2, 0.6, 5))
        side = S2.exp(on, 0.25 * _unit_normal(far, np.linspace(0.2, 0.6, 5)))
        ev = mds.evaluate(side)
        d_curves = ev["dist"][:, mds.far_bundles[b]].min(axis=1)
        sel = d_curves >= 3 * np.sqrt(mds.reach ** 2 + mds.far_discount * ev["dist"][:, k] ** 2)
        assert sel.any()
        # of its bundle's share of the weight (the other bundle's far curve competes by ratio)
        w = ev["weights"][sel]
        share = w[:, k] / (w[:, k] + w[:, mds.far_bundles[b]].sum(axis=1))
        assert np.all(share > 0.99), w
        # on the curves of the bundle the far curve has no say (property (a)'s bound)
        w_on = mds.weights(np.concatenate([curves[i](np.linspace(0.05, 0.85, 5)) for i in mds.far_bundles[b]]))
        assert np.all(w_on[:, k] <= (mds.eps / mds.reach) ** (2 * mds.sharpness) * np.exp(
            mds.sharpness * mds.phase_weight * (1 + 1 / J) ** 2))


def _unit_normal(curve, s):
    """Unit tangent vectors at γ(s) orthogonal to γ'(s) (S²: γ × γ')."""
    x, v = curve(s), curve.velocity(s)
    n = np.cross(x, v)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_lasa_bendedline_whole_sphere_converges():
    """The rule this one replaced (the curves of a bundle weighing equally beyond a reach) had
    an equilibrium 0.083 rad from the goal on LASA BendedLine (a 35 × 35 grid start): six
    curves' weak pulls near the goal balanced a seventh's propagation along its extension.
    Every start of the grid converges now (to 1e-3 in 8 s)."""
    from cdsm_casadi.frontends.bench.common import sphere_grid
    demos = cd.datasets.lasa_s2("BendedLine")
    curves = cd.fit_curves(S2, demos, 12, groups="each")
    mds = cd.MultiCurveDS(curves)
    X = mds.rollout(sphere_grid(35), 0.01, 800)
    assert np.all(np.isfinite(X))
    d = S2.dist(X[:, -1], GOAL)
    assert d.max() < 1e-3, (int(d.argmax()), d.max())


# -- (b) continuity across the boundaries between curves ----------------------------------------
def _segment(a, b, n):
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return S2.exp(np.broadcast_to(a, (n + 1, 3)), t * S2.log(a, b)[None])


def _largest_jumps(field, a, b, ns):
    """max_k |f(x_{k+1}) − f(x_k)| along the geodesic a → b for n = ns steps each."""
    return np.array([np.max(np.linalg.norm(np.diff(field(_segment(a, b, n)), axis=0), axis=1)) for n in ns])


def test_velocity_continuous_across_curve_boundaries(s2_setup):
    """Refining the grid 16× shrinks the largest step of f ~16× (Lipschitz across every
    boundary); a hard nearest-curve selection built from the same single-curve DSs keeps
    its jump (the test can tell a jump from a transition). The grids start at 1600 steps: the
    steepest transition on these lines, between a curve and its bundle's far curve 0.95 rad
    from the goal (pair (0, 3)), is ~1/1000 of the line wide, so 400 steps do not resolve it
    (largest step 400 → 6400: × 0.133 with the plain softmax, × 0.157 with the default cutoff;
    1600 → 25600: × 0.074)."""
    _, labels, curves, mds, singles = s2_setup
    ns = (1600, 6400, 25600)

    def hard(X):
        d = np.stack([S2.dist(X, s.project(X)) for s in singles[:len(curves)]], axis=1)
        F = np.stack([_ambient_f(s, X) for s in singles[:len(curves)]], axis=1)
        return F[np.arange(X.shape[0]), d.argmin(axis=1)]

    pairs = [(0, 1), (0, 2), (1, 2), (0, N_DEMOS)]        # within each group's bundle, and across groups
    for i, j in pairs:
        a, b = curves[i](0.4), curves[j](0.4)
        # extend past both curves so that the segment crosses the whole band between them
        v = S2.log(a, b)
        a2, b2 = S2.exp(a, -0.3 * v), S2.exp(a, 1.3 * v)
        jm = _largest_jumps(lambda X: _ambient_f(mds, X), a2, b2, ns)
        h = 1.6 * S2.dist(a, b) / np.array(ns)
        # the largest step shrinks with the grid like a Lipschitz function's
        assert jm[-1] <= 0.15 * jm[0], (i, j, jm)
        # and stays within the finite-difference bound of the finest grid (mean value theorem)
        slope = jm[-1] / h[-1]
        # + 1e-12: the rounding of a difference of two O(1) values of f (≈ 10 ε |f|); the phase
        # resolution's noise (~1e-8·|∂f/∂s|) is in every jm alike, far below the grid's steps
        # (h ≥ 1.6·0.1/25600 rad times a slope of order 1)
        assert np.all(jm <= 1.5 * slope * h + 1e-12), (i, j, jm, slope * h)
        if labels[i] != labels[j]:
            continue
        jh = _largest_jumps(hard, a2, b2, ns)
        assert jh[-1] >= 0.5 * jh[0] > 0.01, (i, j, jh)


def _rule_parts(mds, singles, X):
    """(F (B, N, 3), t (B, N), d_goal (B,)) from each slot's own CurveDS (an evaluation
    independent of the multi graph): fields, score gaps t_i = U_i − min_j U_j, goal distance."""
    ev = [s.evaluate(X) for s in singles]
    F = np.stack([np.asarray(e["f"]).reshape(X.shape[0], -1) for e in ev], axis=1)
    d2 = np.stack([S2.dist(X, e["pi"]) ** 2 for e in ev], axis=1)
    sig = np.stack([e["sigma"] for e in ev], axis=1)
    a, c = mds.coefficients[:2]
    U = np.log(a + c * d2) + mds.phase_weight * (1 - sig) ** 2
    return F, U - U.min(axis=1, keepdims=True), S2.dist(X, GOAL)


def _boundary_points(mds, singles, a, b, n=3000):
    """Points of the geodesic a → b where a slot crosses the cutoff (t_i = T), the minimiser
    changes, or d_goal crosses r or 2r: the places a jump would hide."""
    X = _segment(a, b, n)
    _, t, dg = _rule_parts(mds, singles, X)
    T, r = mds.cutoff, mds.goal_radius
    idx = set()
    for j in range(t.shape[1]):
        idx |= set(np.flatnonzero(np.diff(np.sign(t[:, j] - T)) != 0).tolist())
    idx |= set(np.flatnonzero(np.diff(t.argmin(axis=1)) != 0).tolist())
    for rr in (r, 2 * r):
        idx |= set(np.flatnonzero(np.diff(np.sign(dg - rr)) != 0).tolist())
    return X[sorted(idx)]


def _jump_ratio(field, x, v, delta):
    """Largest |Δf| on a fine grid (2000 steps, h = δ/1000) of x ± δ·v against the
    Lipschitz-like bound from finite differences on a coarse grid (20 steps, H = δ) of x ± 10δ·v,
    (largest coarse step / H) × h: ≤ ~1 for a Lipschitz f (mean value theorem), ≈ 1000 for a
    jump (a fine step keeps the whole jump, the coarse slope spreads it over H)."""
    def line(half, n):
        t = np.linspace(-half, half, n + 1)[:, None]
        return S2.exp(np.broadcast_to(x, (n + 1, 3)), t * v[None])
    fine = np.linalg.norm(np.diff(field(line(delta, 2000)), axis=0), axis=1).max()
    coarse = np.linalg.norm(np.diff(field(line(10 * delta, 20)), axis=0), axis=1).max()
    # 1e-12: the rounding of a difference of two O(1) values of f (≈ 10 ε |f|)
    return fine / (coarse / 1000 + 1e-12)


def test_no_jump_at_the_cutoff_the_goal_region_and_slot_switches(s2_setup):
    """Dense line scans across every place where the rule switches (a slot reaching the cutoff,
    the minimiser changing, the goal region's two radii): the largest step of f on a 2000-step
    grid stays within 3× the coarse finite-difference slope times the step (a Lipschitz f:
    ≤ ~1, measured ≤ 1.06 at 78 points; a jump ≈ 1000). The same detector on the rule without
    its taper (ŵ = e^{−βt} [t < T], built from the single-curve DSs) finds ratios ≥ 30
    (measured up to 944): it can tell a jump."""
    _, _, curves, mds, singles = s2_setup
    T = mds.cutoff
    g = mds.goal_slot

    def hard(X):
        F, t, dg = _rule_parts(mds, singles, X)
        e = np.exp(-mds.sharpness * t) * (t < T)
        w = e / e.sum(axis=1, keepdims=True)
        return np.einsum("bn,bnk->bk", w, F)

    lines = []
    for i, j in [(0, 1), (1, 2), (0, N_DEMOS)]:
        for s in (0.3, 0.6, 0.9):
            a, b = curves[i](s), curves[j](s)
            v = S2.log(a, b)
            lines.append((S2.exp(a, -0.3 * v), S2.exp(a, 1.3 * v)))
    rng = np.random.default_rng(3)
    for ang in rng.uniform(0, 2 * np.pi, 4):        # radial lines through the goal region
        v = 3 * mds.goal_radius * np.array([np.cos(ang), np.sin(ang), 0.0])
        lines.append((GOAL, S2.exp(GOAL, v)))
    ratios, hard_ratios, n_pts = [], [], 0
    for a, b in lines:
        pts = _boundary_points(mds, singles, a, b)
        u = S2.log(a, b)
        u /= np.linalg.norm(u)
        for x in pts[:6]:
            v = u - np.dot(u, x) * x
            v /= np.linalg.norm(v)
            delta = 2e-4 * min(1.0, 5 * max(S2.dist(x, GOAL), 1e-3))
            ratios.append(_jump_ratio(lambda X: _ambient_f(mds, X), x, v, delta))
            n_pts += 1
    assert n_pts >= 30, n_pts
    assert max(ratios) <= 3.0, sorted(ratios)[-5:]
    # the detector sees the untapered rule's jumps at its cutoff crossings
    a, b = lines[0]
    for x in _boundary_points(mds, singles, a, b)[:6]:
        u = S2.log(a, b)
        v = u - np.dot(u, x) * x
        v /= np.linalg.norm(v)
        hard_ratios.append(_jump_ratio(hard, x, v, 2e-4))
    assert max(hard_ratios) >= 30, hard_ratios
    assert g == mds.n_curves          # the first far curve takes over at the goal


def test_weights_exactly_zero_beyond_the_cutoff_and_one_slot_at_the_goal(s2_setup):
    """The compiled weights against the rule evaluated from each slot's own CurveDS: a slot
    with t ≥ T weighs exactly 0; within r of the goal the goal slot weighs exactly 1 and f is
    its CurveDS's field (to the rounding of the graph against CurveDS: 1e-12)."""
    _, _, curves, mds, singles = s2_setup
    rng = np.random.default_rng(8)
    X = np.concatenate([_segment(curves[0](0.3), curves[N_DEMOS](0.3), 200),
                        S2.exp(np.broadcast_to(GOAL, (50, 3)),
                               np.c_[rng.uniform(-1, 1, (50, 2)) * mds.goal_radius / 1.5, np.zeros(50)])])
    _, t, dg = _rule_parts(mds, singles, X)
    w = mds.weights(X)
    far = t >= mds.cutoff + 1e-9                     # 1e-9: the phases' Newton tolerance in U
    assert far.sum() > 100 and np.all(w[far & (dg[:, None] >= 2 * mds.goal_radius)] == 0.0)
    inner = dg < mds.goal_radius * (1 - 1e-9)
    assert inner.sum() >= 40
    e = np.zeros(mds.n_slots)
    e[mds.goal_slot] = 1.0
    np.testing.assert_array_equal(w[inner], np.broadcast_to(e, (inner.sum(), mds.n_slots)))
    np.testing.assert_allclose(_ambient_f(mds, X[inner]), _ambient_f(singles[mds.goal_slot], X[inner]),
                               rtol=0, atol=1e-12)


def test_goal_region_assumption_every_slot_runs_into_the_goal(s2_setup):
    """Assumption (G) of property (c) 3. on these curves: within 2r of the goal every slot's
    field decreases d_goal (⟨f_i, log_x goal⟩ > 0), so every convex combination does and
    rollouts that enter the region stay in it; the rollouts of the whole-sphere grid that
    reach d_goal < 2r never leave it."""
    _, _, curves, mds, singles = s2_setup
    rng = np.random.default_rng(4)
    r2 = 2 * mds.goal_radius
    ang, rad = rng.uniform(0, 2 * np.pi, 400), r2 * np.sqrt(rng.uniform(0.01, 1, 400))
    X = S2.exp(np.broadcast_to(GOAL, (400, 3)), np.c_[rad * np.cos(ang), rad * np.sin(ang), np.zeros(400)])
    lg = S2.log(X, np.broadcast_to(GOAL, X.shape))
    for s in singles:
        assert np.all(np.einsum("bk,bk->b", _ambient_f(s, X), lg) > 0)
    from cdsm_casadi.frontends.bench.lasa_s2 import sphere_grid
    R = mds.rollout(sphere_grid(8), 0.01, 300)
    dg = S2.dist(R, GOAL)
    for row in dg:
        k = np.argmax(row < r2)
        if row[k] < r2:
            assert np.all(row[k:] < r2)


def test_pruning_bounds_are_lower_bounds_of_the_curves_distances(s2_setup):
    """pruning_bounds' L_ij[cell] against the distance from points of slot i's curve in the cell
    to slot j's extended curve by slot j's own CurveDS projection (the full projection: grid +
    Newton; an independent path): never above it (a bound that was would let the loop skip a
    slot that weighs), and not vacuous (median ≥ 0.9 of the smallest sampled distance; measured
    0.97 over 192 cells, min 0.23)."""
    from cdsm_casadi.symbolic.rollout import driver_constants
    _, _, curves, mds, singles = s2_setup
    GW = (mds.coefficients.shape[0] - 3) // mds.n_slots
    ratios = []
    for i, j in [(0, 1), (1, 0), (0, N_DEMOS), (N_DEMOS, 0), (mds.n_curves, 2), (2, mds.n_curves)]:
        c = driver_constants(mds.systems[i].layout)
        gs = mds.parameter_list[i][c["OFF_GS"]:c["OFF_GS"] + c["G"]]
        L = mds.coefficients[3 + j * GW:3 + j * GW + c["G"] - 1, i]
        cells = [k for k in range(c["G"] - 1) if gs[k] >= 0.0 and gs[k + 1] < 0.999]   # the curve proper
        for k in cells[::3]:
            s = np.linspace(gs[k], gs[k + 1], 9)
            Y = mds.slots[i](s)
            d = S2.dist(Y, singles[j].project(Y))
            # 1e-9: the projection's Newton tolerance in distance (its phase to ~1e-9, |γ'| ≤ ~3)
            assert np.all(L[k] <= d + 1e-9), (i, j, k, L[k], d.min())
            if d.min() > 1e-3:
                ratios.append(L[k] / d.min())
    assert len(ratios) > 50 and np.median(ratios) >= 0.9, (len(ratios), np.median(ratios))


def test_grid_radius_covers_the_curve(s2_setup):
    """pruning_bounds' grid radius ρ_i (C's diagonal block, first row): every point of slot i's
    curve (its own evaluation ``mds.slots[i]``, 4,000 phases: an independent path) lies within
    ρ_i of one of the grid samples the C scan compares with (P's grid features) — a ρ that did
    not would let the loop's grid proof leave out a slot that weighs; and ρ is not vacuous: at
    most 1.2 × half the longest grid cell's chord (the midpoint of that cell is about that far
    from both ends; ARC_MARGIN and half a sub-arc make ρ ≈ 1.08× it)."""
    from cdsm_casadi.symbolic.rollout import driver_constants
    _, _, curves, mds, _ = s2_setup
    GW = (mds.coefficients.shape[0] - 3) // mds.n_slots
    for i in range(mds.n_slots):
        c = driver_constants(mds.systems[i].layout)
        P = np.asarray(mds.parameter_list[i])
        rho = mds.coefficients[3 + i * GW, i]
        g = P[c["OFF_GF"]:c["OFF_GF"] + c["NF"] * c["G"]].reshape(c["G"], c["NF"])
        Y = mds.slots[i](np.linspace(0.0, 1.0, 4000))
        far = np.arccos(np.clip((Y @ g.T).max(axis=1), -1.0, 1.0)).max()   # geodesic, to the nearest
        half_cell = 0.5 * S2.dist(g[:-1], g[1:]).max()
        assert 0 < far <= rho <= 1.2 * half_cell, (i, rho, far, half_cell)


def test_grid_proofs_keep_slots_out_exactly(s2_setup):
    """A returning slot is first checked against its grid (d_j ≥ min_k d(x, g_k) − ρ_j): on the
    fixture some stay out that way, and the rollout is the one where every slot is evaluated at
    every step (test_multi_codegen's tolerance: the warm projections' Newton tolerance)."""
    from cdsm_casadi.symbolic.multi_rollout import COUNTERS
    _, _, _, mds, _ = s2_setup
    x0 = S2.random_point(np.random.default_rng(21), 6)
    st = np.zeros(len(COUNTERS), dtype=np.int64)
    Xp = mds.rollout(x0, 0.01, 300, stats=st)
    try:
        mds.rollout_prune = 0.0
        X0 = mds.rollout(x0, 0.01, 300)
    finally:
        del mds.rollout_prune
    assert dict(zip(COUNTERS, st.tolist()))["grid_proofs"] > 0, dict(zip(COUNTERS, st.tolist()))
    assert np.max(S2.dist(Xp.reshape(-1, 3), X0.reshape(-1, 3))) < 1e-8


# -- (c) convergence: V decreasing, every start converges ---------------------------------------
def test_whole_sphere_converges_and_lyapunov_decreases(s2_setup):
    _, _, curves, mds, _ = s2_setup
    from cdsm_casadi.frontends.bench.lasa_s2 import sphere_grid
    X0 = sphere_grid(10)
    X = mds.rollout(X0, 0.01, 400)
    assert np.all(np.isfinite(X))
    d_end = S2.dist(X[:, -1], GOAL)
    assert np.all(d_end < 1e-2), d_end.max()
    V = mds.lyapunov(X.reshape(-1, 3)).reshape(X.shape[:2])
    assert np.all(V >= 0)
    # at the goal every slot's γ_i(1) is GOAL to exp∘log rounding (END_TOL; measured d_i ≤ 3.5e-15)
    # and its phase is 1: each V_i = 0, and V = −τ log Σ e^0 + τ log N = rounding of τ log N
    # (≈ ε·τ log N ≈ 5e-18; measured 0); f = Σ w_i f_i with each f_i ≈ (k_g + k_nc)·d_i ≤ 1e-13
    # (the tangential term vanishes at phase 1): measured ≤ 2.8e-15; 1e-9 the goal's END_TOL
    assert mds.lyapunov(GOAL) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(mds(GOAL), 0.0, rtol=0, atol=END_TOL)
    # non-increasing up to the discretisation of one step
    inc = np.diff(V, axis=1)
    assert np.all(inc <= 1e-6 * (1 + V[:, :-1])), inc.max()


def test_lyapunov_is_the_soft_min_of_the_single_curve_ones(s2_setup):
    """V(x) from each slot's own CurveDS.lyapunov (an independent evaluation)."""
    _, _, curves, mds, singles = s2_setup
    rng = np.random.default_rng(5)
    X = S2.random_point(rng, 20)
    Vi = np.stack([s.lyapunov(X) for s in singles], axis=1)
    tau, N = mds.lyapunov_width, len(singles)
    ref = -tau * np.log(np.sum(np.exp(-(Vi - Vi.min(1, keepdims=True)) / tau), axis=1)) + Vi.min(1) \
        + tau * np.log(N)
    # the multi graph runs each slot's own projection subgraph, so the phases are the CurveDS's bit
    # for bit (measured: s, σ identical; BLAS is not involved, the curve is the same for both):
    # V_i differ by the rounding of d² and λ(1 − σ)², the soft-min adds a few ε·|V| (|V| ≤ 5.5):
    # ≈ 1e-15, measured 8.9e-16 (default and Prescott kernels); rtol 1e-10 / atol 1e-12 are margin
    # (the same subgraph on the same x resolves ties between Newton iterates alike)
    np.testing.assert_allclose(mds.lyapunov(X), ref, rtol=1e-10, atol=1e-12)
    # exact inequality (the sum has the term e⁰ = 1, so its log is ≥ 0); 1e-12: the rounding of
    # min V_i + τ log N (ε·|V| ≈ 1e-15; measured slack 0)
    assert np.all(ref <= Vi.min(1) + tau * np.log(N) + 1e-12)


def test_single_curve_multi_equals_curve_ds(s2_setup):
    """One curve: no bundle of several, no far curve, the CurveDS with its own defaults."""
    _, _, curves, _, _ = s2_setup
    m1 = cd.MultiCurveDS([curves[0]])
    assert m1.n_slots == 1 and m1.far_curves == []
    singles = [cd.CurveDS(curves[0])]
    rng = np.random.default_rng(2)
    X = S2.random_point(rng, 6)
    # one slot: MultiCurveDS's field, V and rollout are its CurveDS's own calls (weight exactly 1),
    # so bit for bit (measured 0); 1e-14 is rounding margin only
    np.testing.assert_allclose(_ambient_f(m1, X), _ambient_f(singles[0], X), rtol=0, atol=1e-14)
    np.testing.assert_allclose(m1.lyapunov(X), singles[0].lyapunov(X), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(m1.rollout(X[0], 0.01, 30), singles[0].rollout(X[0], 0.01, 30), rtol=0, atol=1e-14)
    # against the full projection at every step: the warm Newton vs the full projection, each
    # resolving the phase to ~1e-8 (≈ 4e-8 summed over 30 steps of dt·|∂f/∂s|·2δs): the warm
    # rollout's bound TOL_WARM, with its reason in test_rollout.py (was 1e-9; measured 0 here)
    np.testing.assert_allclose(m1.rollout(X[0], 0.01, 30), singles[0].rollout(X[0], 0.01, 30, warm_start=False),
                               rtol=0, atol=TOL_WARM)


def test_evaluate_shapes_and_single_point(s2_setup):
    _, _, curves, mds, _ = s2_setup
    x = curves[0](0.3)
    e = mds.evaluate(x)
    N = mds.n_slots
    assert N == len(curves) + len(mds.bundles)        # two bundles of three: a far curve each
    assert e["f"].shape == (3,) and e["weights"].shape == (N,) and e["sigma"].shape == (N,)
    assert e["weights"].sum() == pytest.approx(1.0, abs=1e-12)    # normalised: N·ε ≈ 2e-15 (measured 2.2e-16)
    eb = mds.evaluate(np.stack([x, x]))
    assert eb["f"].shape == (2, 3) and eb["weights"].shape == (2, N)
    # the batch Function is a map of the one-point graph: the same operations per point, bit for bit
    # (measured 0); 1e-14 rounding margin
    np.testing.assert_allclose(eb["f"][1], e["f"], rtol=0, atol=1e-14)
    assert mds.rollout(x, 0.01, 5).shape == (6, 3)
    assert mds.rollout(np.stack([x, x]), 0.01, 5).shape == (2, 6, 3)


def test_so3_two_groups_one_goal():
    """On SO(3) (body-frame fields): each curve's DS on its curve, convergence and V
    non-increasing from random orientations. 3 segments: the DS library test_ds compiles."""
    M = SO3()
    dA, truth = synthetic_demos(M, 2, N_SAMPLES, noise=0.02, rng=3, amplitude=0.8)
    goal = truth(1.0)
    dB, _ = synthetic_demos(M, 2, N_SAMPLES, noise=0.02, rng=4, amplitude=0.8)
    g = M.compose(goal, M.inverse(dB[0][-1]))                  # move group B onto the same goal
    dB = [M.compose(np.broadcast_to(g, d.shape), d) for d in dB]
    curves = cd.fit_curves(M, dA + dB, 3, groups="auto")
    assert [c.info["demos"] for c in curves] == [[0, 1], [2, 3]]
    mds = cd.MultiCurveDS(curves)
    systems = [cd.CurveDS(c, extension=mds.curve_extension) for c in mds.slots]
    for i, c in enumerate(curves):
        on = c(np.linspace(0.1, 0.8, 5))
        f_i = np.asarray(cd.CurveDS(c)(on)).reshape(on.shape[0], -1)
        # property (a) at the separation found here (was a fixed 1e-7): the other slots, at
        # d_j ≥ d_min (0.34 rad measured), weigh ≤ (ε/d_min)^{2β} e^{βλ(1+s_ext)²} of curve i,
        # moving f by at most that times (N − 1)·max|f_j − f_i| (≈ 1e-20 here); plus the rounding of
        # Σ_j w_j f_j (≈ N ε |f|). Measured: 0 (w_i rounds to 1)
        d_min = min(float(np.min(M.dist(on, o.project(on)))) for k, o in enumerate(systems) if k != i)
        F = np.stack([np.asarray(o(on)).reshape(on.shape[0], -1) for o in systems], axis=1)
        spread = np.max(np.linalg.norm(F - f_i[:, None], axis=2))
        bound = ((mds.eps / d_min) ** (2 * mds.sharpness) * np.exp(
            mds.sharpness * mds.phase_weight * (1 + mds.curve_extension) ** 2) * (mds.n_slots - 1) * spread
            + 4 * mds.n_slots * np.finfo(float).eps * np.max(np.abs(f_i)))
        np.testing.assert_allclose(np.asarray(mds(on)).reshape(f_i.shape), f_i, rtol=0, atol=bound)
    x0 = M.random_point(np.random.default_rng(8), 6)
    X = mds.rollout(x0, 0.01, 600)
    assert np.all(M.dist(X[:, -1], goal) < 1e-3)
    V = mds.lyapunov(X.reshape(-1, 4)).reshape(X.shape[:2])
    assert np.all(np.diff(V, axis=1) <= 1e-6 * (1 + V[:, :-1]))


# -- grouping -------------------------------------------------------------------------------------
@pytest.mark.parametrize("manifold", [S2, SO3(), SE3(length_scale=0.5)], ids=lambda m: m.name)
def test_group_demos_recovers_two_separated_groups(manifold):
    demos, labels = _two_groups(manifold, seeds=(3, 4))
    expect = [[k for k in range(len(demos)) if labels[k] == g] for g in (0, 1)]
    assert cd.group_demos(manifold, demos) == expect
    assert cd.group_demos(manifold, demos, n_groups=2) == expect
    # deterministic and independent of the order of the demos
    perm = np.random.default_rng(0).permutation(len(demos))
    got = cd.group_demos(manifold, [demos[k] for k in perm])
    back = sorted(sorted(int(perm[k]) for k in g) for g in got)
    assert back == expect
    # one group's demos stay one group
    assert cd.group_demos(manifold, demos[:N_DEMOS]) == [list(range(N_DEMOS))]


def test_frechet_distance_against_brute_force():
    """The anti-diagonal programme against the recursive definition on small sequences."""
    from functools import lru_cache
    from cdsm_casadi.extensions.grouping import frechet_distance
    rng = np.random.default_rng(1)
    a, b = S2.random_point(rng, 5), S2.random_point(rng, 4)
    D = np.array([[float(S2.dist(p, q)) for q in b] for p in a])

    @lru_cache(maxsize=None)
    def c(i, j):
        if i == 0 and j == 0:
            return D[0, 0]
        prev = min(c(i2, j2) for i2, j2 in ((i - 1, j), (i, j - 1), (i - 1, j - 1)) if i2 >= 0 and j2 >= 0)
        return max(D[i, j], prev)

    # the programme takes max / min of the same distances, no arithmetic: equal up to how a batched
    # dist rounds (≈ ε·π); dist(p, p) = ‖log_p p‖ is rounding, ≈ ε (measured ≤ 3.6e-16)
    assert frechet_distance(S2, a, b) == pytest.approx(c(4, 3), abs=1e-12)
    assert frechet_distance(S2, a, a) == pytest.approx(0.0, abs=1e-12)


# -- bad input ----------------------------------------------------------------------------------
def test_fit_curves_refuses_demos_that_do_not_share_a_goal():
    """Two synthetic groups with their own goals (1.8 rad apart): averaged into one goal, the
    curves fold back near the end, and the DS of such a curve circles there (found by a
    whole-sphere test; CurveDS alone as well). fit_curves names the demo instead."""
    dA, _ = synthetic_demos(S2, 2, N_SAMPLES, noise=0.02, rng=1, amplitude=0.8)
    dB, _ = synthetic_demos(S2, 2, N_SAMPLES, noise=0.02, rng=2, amplitude=0.8)
    ends = np.stack([d[-1] for d in dA + dB])
    assert S2.dist(ends[0], ends[2]) > 1.0          # independent check: the goals differ
    with pytest.raises(ValueError, match=r"do not end at one goal: demo \d ends"):
        cd.fit_curves(S2, dA + dB, J, groups="each")
    with pytest.raises(ValueError, match="do not end at one goal"):
        cd.fit_curves(S2, dA + dB, J, groups="each", end=ends[0])
    # one group with its own goal is fine
    assert len(cd.fit_curves(S2, dA, 3, groups="each")) == 2


def test_bad_input_errors(s2_setup):
    demos, _, curves, mds, _ = s2_setup
    other_goal = cd.fit_curve(S2, [demos[0]], J, end=S2.exp(GOAL, np.array([0.01, 0.0, 0.0])))
    cases = [
        (lambda: cd.MultiCurveDS([]), "no curves"),
        (lambda: cd.MultiCurveDS([curves[0], "x"]), "not a BezierCurve"),
        (lambda: cd.MultiCurveDS([curves[0], other_goal]), "share one goal"),
        (lambda: cd.MultiCurveDS(curves, sharpness=0), "sharpness"),
        (lambda: cd.MultiCurveDS(curves, eps=-1), "eps"),
        (lambda: cd.MultiCurveDS(curves, reach=1e-4), "reach"),
        (lambda: cd.MultiCurveDS(curves, phase_weight=np.nan), "phase_weight"),
        (lambda: cd.MultiCurveDS(curves, bundles=[[0], [1]]), "bundles"),
        (lambda: cd.MultiCurveDS(curves, bundles="two"), "bundles"),
        (lambda: cd.MultiCurveDS(curves, far_curves="mean"), "far_curves"),
        (lambda: cd.MultiCurveDS(curves, far_curves=[curves[0]]), "one per bundle"),
        (lambda: cd.MultiCurveDS(curves, far_curves=[curves[0], other_goal]), "share one goal"),
        (lambda: cd.MultiCurveDS(curves, far_discount=2.0), "far_discount"),
        (lambda: cd.MultiCurveDS(curves, cutoff_ratio=1.0), "cutoff_ratio must be a number > 1"),
        (lambda: cd.MultiCurveDS(curves, cutoff_ratio=np.nan), "cutoff_ratio"),
        (lambda: cd.MultiCurveDS(curves, cutoff_ratio="wide"), "cutoff_ratio"),
        (lambda: cd.MultiCurveDS(curves, goal_radius=-0.01), "goal_radius"),
        (lambda: cd.MultiCurveDS(curves, goal_radius=np.inf), "goal_radius"),
        (lambda: cd.MultiCurveDS(curves, far_segments=0), "far_segments"),
        (lambda: mds(np.zeros(4)), "shape"),
        (lambda: mds(np.array([np.nan, 0, 1.0])), "non-finite"),
        (lambda: mds.rollout(GOAL, 0.0, 3), "dt"),
        (lambda: mds.rollout(GOAL, 0.01, -1), "n_steps"),
        (lambda: mds.rollout(GOAL, 0.01, 2.5), "n_steps"),
        (lambda: cd.fit_curves(S2, demos, J, groups=[[0, 1], [1, 2, 3, 4, 5]]), "in groups 0 and 1"),
        (lambda: cd.fit_curves(S2, demos, J, groups=[[0, 1, 2], []]), "empty"),
        (lambda: cd.fit_curves(S2, demos, J, groups=[[0, 1, 2, 3, 4, 9]]), "there are 6 demos"),
        (lambda: cd.fit_curves(S2, demos, J, groups=[[0, 1, 2]]), "in no group"),
        (lambda: cd.fit_curves(S2, demos, J, groups="some"), "groups must be"),
        (lambda: cd.fit_curves(S2, demos, J, end=None), "end"),
        (lambda: cd.fit_curves(S2, demos, J, start="first"), "start"),
        (lambda: cd.fit_curves(S2, demos, 0), "n_segments"),
        (lambda: cd.fit_curves(S2, [], J), "no demonstrations"),
        (lambda: cd.fit_curves(S2, demos, J, goal_spread=0), "goal_spread"),
        (lambda: cd.group_demos(S2, demos, n_groups=0), "n_groups"),
        (lambda: cd.group_demos(S2, demos, n_groups=7), "n_groups"),
        (lambda: cd.group_demos(S2, demos, min_gap=1.0), "min_gap"),
        (lambda: cd.group_demos(S2, [demos[0][:, :2]]), "shape"),
    ]
    for fn, msg in cases:
        with pytest.raises(ValueError, match=msg):
            fn()
