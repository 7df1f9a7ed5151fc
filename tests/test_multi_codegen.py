"""The multi-curve field as one compiled graph and as generated C (cdsm_casadi.multi_codegen).

Oracle: MultiCurveDS.evaluate(..., reference=True), numpy over each curve's CurveDS (the weight
rule's own formulas), and the compiled in-process functions for the generated C. Small cases
(6-segment S² curves, 3-segment SO(3) curves) so the single-curve kernels are the ones other
tests compile.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi import SO3, Sphere
from cdsm_casadi.datasets import synthetic_demos
from cdsm_casadi.multi_codegen import MultiEvaluator

S2 = Sphere()
TOL = 1e-10          # compiled graph vs numpy reference, generated C vs in-process
KEYS = ("f", "weights", "s", "sigma", "dist", "V")


GOAL = np.array([0.0, 0.0, 1.0])


def _arc(angle0, bend=0.6, length=1.2):
    """A curved path on S² into the north pole (tests/test_multi.py's fan of demos)."""
    def curve(s):
        flat = np.asarray(s, dtype=float).reshape(-1)
        a = angle0 + bend * np.sin(np.pi * flat)
        r = length * (1.0 - flat)
        v = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=-1)
        return S2.exp(np.broadcast_to(GOAL, v.shape), v).reshape(np.shape(s) + (3,))
    return curve


def _s2_curves(seed=1, noise=0.005):
    """Four curves: two fans of two paths from opposite sides into the pole."""
    demos = [synthetic_demos(S2, 1, 60, noise=noise, rng=10 * seed + k,
                             ground_truth=_arc(a + 0.12 * k))[0][0]
             for a in (0.0, 0.9 * np.pi) for k in range(2)]
    return cd.fit_curves(S2, demos, 6, groups="each")


@pytest.fixture(scope="module")
def s2():
    curves = _s2_curves()
    return curves, cd.MultiCurveDS(curves)


@pytest.fixture(scope="module")
def so3():
    M = SO3()
    dA, truth = synthetic_demos(M, 2, 60, noise=0.02, rng=3, amplitude=0.8)
    goal = truth(1.0)
    dB, _ = synthetic_demos(M, 2, 60, noise=0.02, rng=4, amplitude=0.8)
    g = M.compose(goal, M.inverse(dB[0][-1]))
    dB = [M.compose(np.broadcast_to(g, d.shape), d) for d in dB]
    curves = cd.fit_curves(M, dA + dB, 3, groups="auto")
    return curves, cd.MultiCurveDS(curves)


def _compare(a, b, tol=TOL):
    for k in KEYS:
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=0, atol=tol, err_msg=k)


@pytest.mark.parametrize("case", ["s2", "so3"])
def test_compiled_field_equals_numpy_reference(case, request):
    curves, mds = request.getfixturevalue(case)
    M = mds.manifold
    rng = np.random.default_rng(5)
    on = np.concatenate([c(np.linspace(0.0, 1.0, 7)) for c in curves])
    X = np.concatenate([M.random_point(rng, 21), on])
    _compare(mds.evaluate(X), mds.evaluate(X, reference=True))
    _compare(mds.evaluate(X[0]), mds.evaluate(X[0], reference=True))
    np.testing.assert_allclose(mds(X[1]), mds.evaluate(X[1], reference=True)["f"], rtol=0, atol=TOL)
    # no far curves, and other bundles with other numbers: the same graph, other inputs
    for kw in ({"far_curves": None}, {"bundles": "one", "sharpness": 6.0, "far_discount": 0.1}):
        other = cd.MultiCurveDS(curves, **kw)
        _compare(other.evaluate(X), other.evaluate(X, reference=True))


def test_compiled_rollout_is_the_reference_step_and_converges(s2):
    curves, mds = s2
    M = mds.manifold
    x0 = M.random_point(np.random.default_rng(6), 5)
    X = mds.rollout(x0, 0.01, 30)
    ref = [x0]
    for _ in range(30):
        ref.append(M.exp(ref[-1], 0.01 * mds.evaluate(ref[-1], reference=True)["f"]))
    np.testing.assert_allclose(X, np.stack(ref, axis=1), rtol=0, atol=1e-9)
    X = mds.rollout(x0, 0.01, 600)
    assert np.all(np.isfinite(X))
    assert np.all(M.dist(X[:, -1], mds.goal) < 1e-3)
    assert mds.rollout(x0[0], 0.01, 3).shape == (4, 3)


@pytest.mark.parametrize("case", ["s2", "so3"])
def test_warm_rollout_follows_the_full_projections(case, request):
    """The warm-started loop against the block of full projections (an independent path: grid
    scan + Newton on every curve at every step): the same trajectories to the Newton tolerance,
    with most curve-steps warm."""
    from cdsm_casadi.multi_rollout import COUNTERS
    curves, mds = request.getfixturevalue(case)
    M = mds.manifold
    x0 = M.random_point(np.random.default_rng(11), 6)
    st = np.zeros(len(COUNTERS), dtype=np.int64)
    Xw = mds.rollout(x0, 0.01, 300, stats=st)
    Xc = mds.rollout(x0, 0.01, 300, warm_start=False)
    assert np.max(M.dist(Xw.reshape(-1, *M.point_shape), Xc.reshape(-1, *M.point_shape))) < 1e-6
    counts = dict(zip(COUNTERS, st.tolist()))
    total = 6 * 300 * mds.n_slots
    # every slot-step: warm, restarted from the nearest grid sample, fully projected, or pruned
    done = counts["warm_steps"] + counts["grid_restarts"] + counts["full_projections"]
    assert done + counts["pruned"] == total, counts
    assert counts["warm_steps"] > 0.9 * done, counts


@pytest.mark.parametrize("case", ["s2", "so3"])
def test_pruned_rollout_matches_the_unpruned_one(case, request):
    """Pruning leaves out only slots proven to weigh < 1e-9 of the heaviest: against the same
    loop with every slot at every step (prune = 0), the trajectories agree to 1e-8, and slots
    were in fact left out (random starts on the whole manifold, far from most curves)."""
    from cdsm_casadi.multi_rollout import COUNTERS
    curves, mds = request.getfixturevalue(case)
    M = mds.manifold
    x0 = M.random_point(np.random.default_rng(12), 6)
    assert mds.effective_prune == 1e-9
    st = np.zeros(len(COUNTERS), dtype=np.int64)
    Xp = mds.rollout(x0, 0.01, 300, stats=st)
    st0 = np.zeros(len(COUNTERS), dtype=np.int64)
    try:
        mds.rollout_prune = 0.0
        X0 = mds.rollout(x0, 0.01, 300, stats=st0)
    finally:
        del mds.rollout_prune
    pruned = dict(zip(COUNTERS, st.tolist()))["pruned"]
    assert pruned > 0.05 * 6 * 300 * mds.n_slots, dict(zip(COUNTERS, st.tolist()))
    assert dict(zip(COUNTERS, st0.tolist()))["pruned"] == 0
    assert np.max(M.dist(Xp.reshape(-1, *M.point_shape), X0.reshape(-1, *M.point_shape))) < 1e-8


def test_threaded_rollout_is_the_serial_one(s2):
    """The batch split over two POSIX threads (one set of work arrays each): the same
    trajectories bit for bit, the counters summed over the threads."""
    from cdsm_casadi.multi_rollout import COUNTERS
    _, mds = s2
    x0 = S2.random_point(np.random.default_rng(5), 9)
    st1, st2 = np.zeros(len(COUNTERS), dtype=np.int64), np.zeros(len(COUNTERS), dtype=np.int64)
    X1 = mds.rollout(x0, 0.01, 150, stats=st1)
    try:
        mds.rollout_threads = 2
        X2 = mds.rollout(x0, 0.01, 150, stats=st2)
    finally:
        del mds.rollout_threads
    assert np.array_equal(X1, X2)
    assert np.array_equal(st1, st2)


def test_pruning_needs_a_metric_distance():
    """The bound is the triangle inequality: on for ℝⁿ, S², SO(3), SPD; off for SE(3)'s screw
    distance and for a subclass that redefines the distance."""
    from cdsm_casadi.multi_rollout import prunable

    class Squashed(Sphere):
        def sq_dist(self, x, y):
            return 0.5 * super().sq_dist(x, y)

    assert all(prunable(M) for M in (cd.Euclidean(2), S2, SO3(), cd.SPD(2)))
    assert not prunable(cd.SE3())
    assert not prunable(Squashed())


def test_rollout_counters_and_prune_are_checked(s2):
    from cdsm_casadi.multi_rollout import COUNTERS
    _, mds = s2
    x0 = S2.random_point(np.random.default_rng(3), 2)
    with pytest.raises(ValueError, match="int64 array of 7 counters"):
        mds.rollout(x0, 0.01, 5, stats=np.zeros(5, dtype=np.int64))
    with pytest.raises(ValueError, match="int64 array"):
        mds.rollout(x0, 0.01, 5, stats=np.zeros(len(COUNTERS)))
    try:
        mds.rollout_prune = 1.5
        with pytest.raises(ValueError, match="prune must lie in"):
            mds.rollout(x0, 0.01, 5)
    finally:
        del mds.rollout_prune


def test_generate_load_set_curves_without_recompile(s2, tmp_path):
    curves, mds = s2
    ev = mds.generate(tmp_path, "mds_s2")
    assert ev.rollout_prune == mds.effective_prune == 1e-9      # the same loop, the same pruning
    rng = np.random.default_rng(7)
    X = S2.random_point(rng, 11)
    np.testing.assert_allclose(ev.f(X[0]), mds(X[0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.f_batch(X), mds(X), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.rollout(X[:3], 0.01, 60), mds.rollout(X[:3], 0.01, 60), rtol=0, atol=1e-12)
    # 4 threads of the generated evaluator, bit for bit against serial calls
    pts = S2.random_point(rng, 4 * 9).reshape(4, 9, 3)
    serial = [(ev.f_batch(c), [ev.f(p) for p in c]) for c in pts]
    got = [None] * 4

    def work(i):
        got[i] = (ev.f_batch(pts[i]), [ev.f(p) for p in pts[i]])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(np.array_equal(s[0], g[0]) and all(np.array_equal(a, b) for a, b in zip(s[1], g[1]))
               for s, g in zip(serial, got))
    lib, mtime = ev.library_path, (tmp_path / "mds_s2.so").stat().st_mtime_ns
    # re-fitted curves (other demos, same segments and phase layers): new parameters, same library
    new = _s2_curves(seed=5, noise=0.01)
    ev.set_curves(new)
    want = cd.MultiCurveDS(new)
    assert ev.library_path == lib and (tmp_path / "mds_s2.so").stat().st_mtime_ns == mtime
    np.testing.assert_allclose(ev.f_batch(X), want(X), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.rollout(X[0], 0.01, 30), want.rollout(X[0], 0.01, 30), rtol=0, atol=1e-12)
    # a second loader of the same manifest starts from the generated curves
    ev2 = MultiEvaluator(tmp_path / "mds_s2.json")
    np.testing.assert_allclose(ev2.f(X[0]), mds(X[0]), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="compiled for"):
        ev.set_curves(new[:3])
    with pytest.raises(ValueError, match="segments"):
        ev.set_curves(cd.fit_curves(S2, [c(np.linspace(0, 1, 60)) for c in new], 4, groups="each"))


def test_c_api_program_against_python(s2, tmp_path):
    """A C program against the generated header (name_query, name_rollout with the generated P,
    H, C) gives MultiCurveDS's field and warm rollout."""
    import shutil
    import subprocess
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    curves, mds = s2
    mds.generate(tmp_path, "mds_c")
    x0 = curves[1](0.2) + np.array([0.0, 0.02, 0.0])
    x0 /= np.linalg.norm(x0)
    prog = tmp_path / "main.c"
    prog.write_text("""
#include <stdio.h>
#include <stdlib.h>
#include "mds_c.h"
int main(void) {
  long long na, nr, ni, nw; mds_c_workspace ws; int k, n = 40;
  double x[3] = {%r, %r, %r}, f[3], w[16], X[41 * 3];
  mds_c_api_work_sizes(&na, &nr, &ni, &nw);
  ws.arg = malloc(sizeof(double*) * na); ws.res = malloc(sizeof(double*) * nr);
  ws.iw = malloc(sizeof(long long) * (ni + 1)); ws.w = malloc(sizeof(double) * nw);
  if (mds_c_n_slots() > 16) return 2;
  if (mds_c_query(x, mds_c_default_P(), mds_c_default_H(), mds_c_default_C(), f, w, &ws)) return 1;
  printf("%%.17g %%.17g %%.17g\\n", f[0], f[1], f[2]);
  for (k = 0; k < mds_c_n_slots(); ++k) printf("%%.17g ", w[k]);
  printf("\\n");
  if (mds_c_rollout(x, mds_c_default_P(), mds_c_default_H(), mds_c_default_C(), 0.01, n, X, &ws)) return 1;
  printf("%%.17g %%.17g %%.17g\\n", X[3 * n], X[3 * n + 1], X[3 * n + 2]);
  return 0;
}
""" % tuple(float(v) for v in x0))
    exe = tmp_path / "main"
    subprocess.run(["gcc", "-O1", "-o", str(exe), str(prog), str(tmp_path / "mds_c.so"), "-lm",
                    f"-Wl,-rpath,{tmp_path}"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split("\n")
    f = np.array(out[0].split(), dtype=float)
    w = np.array(out[1].split(), dtype=float)
    xn = np.array(out[2].split(), dtype=float)
    ev = mds.evaluate(x0)
    np.testing.assert_allclose(f, ev["f"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(w, ev["weights"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(xn, mds.rollout(x0, 0.01, 40)[-1], rtol=0, atol=1e-12)


def test_in_process_calls_are_thread_safe(s2):
    _, mds = s2
    rng = np.random.default_rng(8)
    pts = S2.random_point(rng, 4 * 30)
    chunks = pts.reshape(4, 30, 3)
    serial = [([mds(x) for x in c], mds(c), mds.rollout(c[:2], 0.01, 10)) for c in chunks]
    got = [None] * 4
    barrier = threading.Barrier(4)

    def work(i):
        barrier.wait()
        got[i] = ([mds(x) for x in chunks[i]], mds(chunks[i]), mds.rollout(chunks[i][:2], 0.01, 10))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s, g in zip(serial, got):
        assert all(np.array_equal(a, b) for a, b in zip(s[0], g[0]))
        assert np.array_equal(s[1], g[1]) and np.array_equal(s[2], g[2])


def test_bad_input_errors(s2, tmp_path):
    curves, mds = s2
    ev = mds.generate(tmp_path, "mds_bad")
    x = curves[0](0.5)
    cases = [
        (lambda: mds(np.array([1.0, 1.0, 0.0])), "not a unit vector"),
        (lambda: mds.evaluate(np.array([[np.inf, 0.0, 0.0]])), "non-finite"),
        (lambda: ev.f(np.zeros(4)), "shape"),
        (lambda: ev.f(np.array([0.0, 0.0, 2.0])), "not a unit vector"),
        (lambda: ev.f(np.array([np.nan, 0.0, 1.0])), "non-finite"),
        (lambda: ev.f(np.stack([x, x])), "one point"),
        (lambda: ev.f_batch(x), "batch"),
        (lambda: ev.rollout(x, -0.1, 3), "dt"),
        (lambda: ev.rollout(x, 0.1, -3), "n_steps"),
        (lambda: mds.generate(tmp_path, "not an identifier"), "identifier"),
        (lambda: MultiEvaluator(tmp_path / "missing.json"), "cannot read"),
    ]
    for fn, msg in cases:
        with pytest.raises(ValueError, match=msg):
            fn()
