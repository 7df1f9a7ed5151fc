"""Fitting on SPD(n ≥ 4) (issue 25): the closed-form Jacobians of the fitting NLP
(``build_curve_fit_nlp(..., jacobians="closed-form")``, ``fit_curve``'s default on SPD(n ≥ 4)).

* Oracle: the inlined NLP (CasADi's automatic Jacobians of the same maps), where it is feasible
  (SPD(2), SPD(3)): objective, gradient and Gauss–Newton Hessian at random decision variables,
  and the fitted curve.
* SPD(6) itself, in CasADi's virtual machine (no compile in the tests: the first compiled SPD(6)
  fit, ≈ 20 s, is ``cdsm bench fit --manifold SPD6``): converges to a curve as close to the
  demos as their noise, continuous at the joints.
* Compiled (SPD(4), small): the same curve as the VM, and a later process loads the libraries
  through the index without building the NLP.
* ``SPD4`` … ``SPD6`` in ``cdsm fit``'s manifolds and their CSV columns.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from cdsm_casadi import datasets as D
from cdsm_casadi.curves import fitting
from cdsm_casadi.curves.fitting import fit_curve, initial_guess, validate_demos
from cdsm_casadi.frontends.recordings import MANIFOLDS, is_manifold_name, manifold_for, read_recordings
from cdsm_casadi.geometry.manifolds import SPD, Sphere
from cdsm_casadi.problems.curve_fit import build_curve_fit_nlp

from conftest import FIT_TOL, random_bezier_curve, seed_of

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: closed-form vs automatic Jacobians: the same formulas in exact arithmetic; what differs is
#: rounding (Daleckii–Krein divided differences on Jacobi eigen-decompositions converged to
#: rounding, against AD through the Padé expm and Denman–Beavers logm, each accurate to ~1e-13
#: for κ ≤ 1e4: linalg.py). Measured ≤ 3e-15 relative on these data (κ(S) ≲ 10); the bound
#: leaves two orders of magnitude above the matrix functions' own accuracy.
JAC_REL = 1e-11


def _problem(m, n_demos=3, n_samples=40, J=3, seed=5):
    demos, _ = D.synthetic_demos(m, n_demos, n_samples, noise=0.05, rng=seed)
    X, S = validate_demos(m, demos, None)
    s, x = np.concatenate(S), np.concatenate(X)
    seg = np.minimum(np.floor(s * J).astype(int), J - 1)
    t = s * J - seg
    return demos, X, S, J, [t[seg == j] for j in range(J)], [x[seg == j] for j in range(J)]


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("end_fixed", [False, True], ids=["free-end", "fixed-end"])
def test_closed_form_nlp_matches_automatic_jacobians(n, end_fixed):
    """f, ∇f and the Gauss–Newton Hessian of the closed-form NLP equal the inlined NLP's at the
    initial guess and at random decision variables (padded slots included)."""
    m = SPD(n)
    demos, X, S, J, t_loc, x_loc = _problem(m)
    slots = [len(v) + k for v, k in zip(t_loc, (3, 0, 5))]
    x_end = fitting.karcher_mean(m, np.stack([d[-1] for d in X])) if end_fixed else None
    p0, frame0, z0 = initial_guess(m, X, S, J, x_end)
    ref = build_curve_fit_nlp(m, J, slots, end_fixed=end_fixed)
    cf = build_curve_fit_nlp(m, J, slots, end_fixed=end_fixed, jacobians="closed-form")
    P = ref.pack(p0, frame0, x_end, t_loc, x_loc)
    assert np.array_equal(P, cf.pack(p0, frame0, x_end, t_loc, x_loc))
    rng = np.random.default_rng(11)
    for z in [z0] + [z0 + 0.1 * rng.standard_normal(z0.shape) for _ in range(2)]:
        f_ref, g_ref, H_ref = (np.array(v) for v in ref.hess_gn(z, P))
        f_cf, g_cf = (np.array(v) for v in cf.grad(z, P))
        H_cf = np.array(cf.hess_gn(z, P))
        assert abs(f_cf.item() - f_ref.item()) <= JAC_REL * abs(f_ref.item())
        assert abs(float(cf.fval(z, P)) - f_ref.item()) <= JAC_REL * abs(f_ref.item())
        assert np.max(np.abs(g_cf - g_ref)) <= JAC_REL * np.max(np.abs(g_ref))
        assert np.max(np.abs(H_cf - H_ref)) <= JAC_REL * np.max(np.abs(H_ref))
        assert np.array_equal(np.array(cf.chain(z, P)), np.array(ref.chain(z, P)))


def test_closed_form_fit_is_the_inlined_fit_spd3():
    """The same curve as the inlined NLP on SPD(3) (end="mean"): the same objective, gradient and
    Hessian up to rounding give the same iterates. The bound is the curves' distance IPOPT's
    stopping test (‖∇f‖∞ ≤ 1e-10) leaves through the objective's curvature, not derived here: a
    sanity level (measured 1e-14)."""
    m = SPD(3)
    demos, _ = D.synthetic_demos(m, 3, 60, noise=0.02, rng=0)
    a = fit_curve(m, demos, 4, end="mean", compile=False, jacobians="inlined")
    b = fit_curve(m, demos, 4, end="mean", compile=False, jacobians="closed-form")
    assert a.info["status"] in SUCCESS and b.info["status"] in SUCCESS
    assert abs(a.info["objective"] - b.info["objective"]) <= JAC_REL * a.info["objective"]
    s = np.linspace(0.0, 1.0, 201)
    assert float(np.max(m.dist(a(s), b(s)))) < 1e-8


def test_spd6_fit_recovers_exact_composite_bezier_vm():
    """SPD(6), three noise-free demos of 60 samples of a random 4-segment composite Bézier curve
    (the issue's sizes), in the VM with the default (closed-form) Jacobians: fitted to numerical
    zero, the same control points (the parametrisation is unique), C⁰ at the joints."""
    m = SPD(6)
    assert fitting.default_jacobians(m) == "closed-form"
    assert fitting.default_jacobians(SPD(3)) == "inlined"
    truth = random_bezier_curve(m, 4, np.random.default_rng(seed_of("exact", m.name)), size=0.3)
    demos, _ = D.synthetic_demos(m, 3, 60, noise=0.0, ground_truth=truth, time_warp=0.0, rng=0)
    c = fit_curve(m, demos, 4, trim_rest=0, compile=False)      # every sample (test_fitting's reason)
    assert c.info["status"] in SUCCESS
    assert c.info["residual_mean"] < FIT_TOL["exact_fit"], c.info
    s = np.linspace(0.0, 1.0, 201)
    assert float(np.max(m.dist(c(s), truth(s)))) < FIT_TOL["exact_fit"]
    for j in range(4):
        assert float(m.dist(c.base_points[j], truth.base_points[j])) < FIT_TOL["exact_fit"]
        assert np.abs(c.w3[j] - truth.w3[j]).max() < FIT_TOL["exact_fit"]
    for j in range(3):   # C⁰ by construction: rounding between the graph's and numpy's exp
        assert float(m.dist(m.exp(c.base_points[j], c.w3[j]), c.base_points[j + 1])) < 1e-10


def test_compiled_closed_form_matches_vm_and_loads_from_its_index(tmp_path, monkeypatch):
    """SPD(4), compiled into an empty cache: the VM's curve (FIT_TOL['compiled']); a later
    process (the solver cache cleared) loads both libraries through the index without
    building the NLP (building raises here)."""
    monkeypatch.setenv("CDSM_CACHE_DIR", str(tmp_path))
    m = SPD(4)
    demos, _ = D.synthetic_demos(m, 2, 30, noise=0.02, rng=3)
    vm = fit_curve(m, demos, 2, compile=False)
    first = fit_curve(m, demos, 2)
    assert len(list(tmp_path.glob("curve_fit_closed_*.json"))) == 1
    assert len(list(tmp_path.glob("curve_fit_*.so"))) == 2
    assert np.max(np.abs(first.to_vector() - vm.to_vector())) <= FIT_TOL["compiled"]

    def no_build(*args, **kwargs):
        raise AssertionError("the NLP was built although its libraries are indexed")

    monkeypatch.setattr(fitting, "_CACHE", {})
    monkeypatch.setattr(fitting, "build_curve_fit_nlp", no_build)
    again = fit_curve(m, demos, 2)
    assert np.array_equal(again.to_vector(), first.to_vector())


def test_jacobians_argument_is_checked():
    demos = [Sphere().random_point(np.random.default_rng(1), size=5)]
    with pytest.raises(ValueError, match="closed-form.*SPD"):
        fit_curve(Sphere(), demos, 2, jacobians="closed-form", compile=False)
    with pytest.raises(ValueError, match="jacobians"):
        fit_curve(Sphere(), demos, 2, jacobians="ad", compile=False)
    with pytest.raises(ValueError, match="jacobians"):
        build_curve_fit_nlp(Sphere(), 2, [4, 4], jacobians="closed-form")


@pytest.mark.parametrize("n", [4, 5, 6])
def test_spd_n_recordings(tmp_path, n):
    """``SPD4`` … ``SPD6`` are ``cdsm fit`` manifolds; a CSV of the upper triangle p11, p12, …, pnn
    (a time column first) reads back as the matrices."""
    name = f"SPD{n}"
    assert name in MANIFOLDS and is_manifold_name(name) and manifold_for(name) == SPD(n)
    m = SPD(n)
    X = m.random_point(np.random.default_rng(n), size=6)
    iu = np.triu_indices(n)
    header = ["t"] + [f"p{i + 1}{j + 1}" for i, j in zip(*iu)]
    rows = np.column_stack([0.1 * np.arange(6), X[:, iu[0], iu[1]]])
    path = tmp_path / "demo.csv"
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(f"{v:.17g}" for v in r) for r in rows) + "\n")
    rec = read_recordings([path], name)
    assert np.array_equal(rec.demos[0], X)
    assert not is_manifold_name("SPD7")


@pytest.mark.parametrize("m", [SPD(4), Sphere()], ids=["SPD4-closed-form", "S2-inlined"])
def test_concurrent_fits_match_serial(m):
    """Three threads fitting different data sets through one cached solver give the serial fits'
    curves (fit_curve serialises a shared solver's solves: without it, three threads crashed the
    process, segfault or heap corruption, on S² too; the closed-form gradient / Hessian memo is
    per thread)."""
    data = [D.synthetic_demos(m, 2, 20, noise=0.02, rng=seed, time_warp=0.0)[0] for seed in (1, 2, 3)]
    serial = [fit_curve(m, d, 2, compile=False).to_vector() for d in data]
    out = [None] * len(data)

    def work(i):
        out[i] = fit_curve(m, data[i], 2, compile=False).to_vector()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(data))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(out, serial):
        assert np.array_equal(a, b)
