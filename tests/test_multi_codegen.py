"""The multi-curve field as one compiled graph and as generated C (cdsm_casadi.execution.multi_codegen).

Oracle: MultiCurveDS.evaluate(..., reference=True), numpy over each curve's CurveDS (the weight
rule's own formulas), and the compiled in-process functions for the generated C. Small cases
(6-segment S² curves, 3-segment SO(3) curves) so the single-curve kernels are the ones other
tests compile.
"""
from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi import SO3, Sphere
from cdsm_casadi.frontends.datasets import synthetic_demos
from cdsm_casadi.evaluators.multi_evaluator import MultiEvaluator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from conftest import TOL as TOLS  # noqa: E402
from test_rollout import TOL_WARM  # noqa: E402  (warm vs full projection: its reason there)

S2 = Sphere()
#: the one compiled graph vs the numpy reference over each CurveDS's evaluate: the graph runs each
#: slot's own projection subgraph, so s and σ agree bit for bit (measured; BLAS is not involved)
#: and f, weights, dist, V differ by the rounding of the weight rule's formulas in numpy vs SX
#: (≈ N ε |f|: measured ≤ 1.3e-15 under the default and Prescott kernels); 1e-10 is margin, and
#: far below what a projection that resolved a tie between Newton iterates otherwise would show
#: (δs ~ 1e-8 → |∂f/∂s|·δs ~ 1e-8 in f)
TOL = 1e-10
#: generated C vs the in-process CasADi Function of the same SX graph: the same operations in the
#: same order (one C statement per node, no FMA on baseline x86-64 gcc flags, the same libm), so bit
#: for bit (measured 0, both kernels); 1e-12 (conftest TOL['codegen']) is rounding margin only,
#: also for the rollouts (both run multi_rollout's C loop over the same graph's kernels)
TOL_C = TOLS["codegen"]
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
    # the warm C loop vs a full projection per step (the reference's): each resolves the phase to
    # ~1e-8 only (conftest.phase_resolution; the warm Newton stops at a step ≤ NEWTON_TOL), a tie
    # resolved differently moves a step by dt·|∂f/∂s|·δs ≲ 1e-9, ≲ 4e-8 over 30 steps: the warm
    # rollout's level TOL_WARM, its reason in test_rollout.py (was 1e-9; measured 9e-11)
    np.testing.assert_allclose(X, np.stack(ref, axis=1), rtol=0, atol=TOL_WARM)
    X = mds.rollout(x0, 0.01, 600)
    assert np.all(np.isfinite(X))
    assert np.all(M.dist(X[:, -1], mds.goal) < 1e-3)
    assert mds.rollout(x0[0], 0.01, 3).shape == (4, 3)


@pytest.mark.parametrize("case", ["s2", "so3"])
def test_warm_rollout_follows_the_full_projections(case, request):
    """The warm-started loop against the block of full projections (an independent path: grid
    scan + Newton on every curve at every step): the same trajectories to the Newton tolerance,
    with most curve-steps warm."""
    from cdsm_casadi.symbolic.multi_rollout import COUNTERS
    curves, mds = request.getfixturevalue(case)
    M = mds.manifold
    x0 = M.random_point(np.random.default_rng(11), 6)
    st = np.zeros(len(COUNTERS), dtype=np.int64)
    Xw = mds.rollout(x0, 0.01, 300, stats=st)
    Xc = mds.rollout(x0, 0.01, 300, warm_start=False)
    # TOL_WARM (test_rollout.py): measured ≤ 3e-9 (SO(3)), 1.1e-10 (S²)
    assert np.max(M.dist(Xw.reshape(-1, *M.point_shape), Xc.reshape(-1, *M.point_shape))) < TOL_WARM
    counts = dict(zip(COUNTERS, st.tolist()))
    total = 6 * 300 * mds.n_slots
    # every slot-step: warm, restarted from the nearest grid sample, fully projected, or pruned
    done = counts["warm_steps"] + counts["grid_restarts"] + counts["full_projections"]
    assert done + counts["pruned"] == total, counts
    assert counts["warm_steps"] > 0.9 * done, counts


@pytest.mark.parametrize("case", ["s2", "so3"])
def test_pruned_rollout_matches_the_unpruned_one(case, request):
    """The loop skips only slots whose weights it proves to be 0 (beyond the rule's cutoff, or
    all but the goal slot in the goal ball; the prune threshold 1e-9 is looser than the cutoff):
    against the same loop with every slot at every step (prune = 0), the trajectories agree to
    1e-8, and slots were in fact left out (random starts on the whole manifold)."""
    from cdsm_casadi.symbolic.multi_rollout import COUNTERS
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
    # a left-out slot weighs exactly 0, so the two loops differ only by their warm projections'
    # histories: phases within the Newton tolerance (rollout.NEWTON_TOL, exact steps: error ≈
    # C·step² ≤ 1e-9), which move f by ≤ |∂f/∂s|·1e-9 a step; summed over 300 steps of 0.01 s
    # ≤ ~1e-9 (the flow contracts towards the goal): 1e-8 is margin on that worst case (measured
    # 8e-13 on S²)
    assert np.max(M.dist(Xp.reshape(-1, *M.point_shape), X0.reshape(-1, *M.point_shape))) < 1e-8


def test_threaded_rollout_is_the_serial_one(s2):
    """The batch split over two POSIX threads (one set of work arrays each): the same
    trajectories bit for bit, the counters summed over the threads."""
    from cdsm_casadi.symbolic.multi_rollout import COUNTERS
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
    from cdsm_casadi.symbolic.multi_rollout import prunable

    class Squashed(Sphere):
        def sq_dist(self, x, y):
            return 0.5 * super().sq_dist(x, y)

    assert all(prunable(M) for M in (cd.Euclidean(2), S2, SO3(), cd.SPD(2)))
    assert not prunable(cd.SE3())
    assert not prunable(Squashed())


def test_rollout_counters_and_prune_are_checked(s2):
    from cdsm_casadi.symbolic.multi_rollout import COUNTERS
    _, mds = s2
    x0 = S2.random_point(np.random.default_rng(3), 2)
    with pytest.raises(ValueError, match=f"int64 array of {len(COUNTERS)} counters"):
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
    np.testing.assert_allclose(ev.f(X[0]), mds(X[0]), rtol=0, atol=TOL_C)
    np.testing.assert_allclose(ev.f_batch(X), mds(X), rtol=0, atol=TOL_C)
    np.testing.assert_allclose(ev.rollout(X[:3], 0.01, 60), mds.rollout(X[:3], 0.01, 60), rtol=0, atol=TOL_C)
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
    lib, mtime = ev.library_path, (tmp_path / "libmds_s2.so").stat().st_mtime_ns
    # re-fitted curves (other demos, same segments and phase layers): new parameters, same library
    new = _s2_curves(seed=5, noise=0.01)
    ev.set_curves(new)
    want = cd.MultiCurveDS(new)
    assert ev.library_path == lib and (tmp_path / "libmds_s2.so").stat().st_mtime_ns == mtime
    np.testing.assert_allclose(ev.f_batch(X), want(X), rtol=0, atol=TOL_C)
    np.testing.assert_allclose(ev.rollout(X[0], 0.01, 30), want.rollout(X[0], 0.01, 30), rtol=0, atol=TOL_C)
    # a second loader of the same manifest starts from the generated curves
    ev2 = MultiEvaluator(tmp_path / "mds_s2.json")
    np.testing.assert_allclose(ev2.f(X[0]), mds(X[0]), rtol=0, atol=TOL_C)
    with pytest.raises(ValueError, match="compiled for"):
        ev.set_curves(new[:3])
    with pytest.raises(ValueError, match="segments"):
        ev.set_curves(cd.fit_curves(S2, [c(np.linspace(0, 1, 60)) for c in new], 4, groups="each"))


def _run_c(prog, directory, name):
    """Compile ``prog`` against ``directory/name.h`` and ``libname.so`` with the documented link line (docs/deploy.md)
    (``-I<dir> -L<dir> -lname -lm -Wl,-rpath,<dir>``, -Wall -Werror), run it, return its stdout."""
    import subprocess
    exe = directory / f"{prog.stem}_exe"
    cc = subprocess.run(["gcc", "-O1", "-Wall", "-Werror", str(prog), f"-I{directory}", f"-L{directory}",
                         f"-l{name}", "-lm", f"-Wl,-rpath,{directory}", "-o", str(exe)],
                        capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True)
    assert run.returncode == 0, (run.returncode, run.stdout, run.stderr)
    return run.stdout


def test_c_api_program_against_python(s2, tmp_path):
    """A C program against the generated header (name_query, name_rollout with the generated P,
    H, C) gives MultiCurveDS's field and warm rollout."""
    import shutil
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
    out = _run_c(prog, tmp_path, "mds_c").split("\n")   # %.17g: the doubles exactly
    f = np.array(out[0].split(), dtype=float)
    w = np.array(out[1].split(), dtype=float)
    xn = np.array(out[2].split(), dtype=float)
    ev = mds.evaluate(x0)
    np.testing.assert_allclose(f, ev["f"], rtol=0, atol=TOL_C)
    np.testing.assert_allclose(w, ev["weights"], rtol=0, atol=TOL_C)
    np.testing.assert_allclose(xn, mds.rollout(x0, 0.01, 40)[-1], rtol=0, atol=TOL_C)


def _concurrently(call, n=4):
    """``[call(0), …, call(n − 1)]``, each from its own thread, all started together (a thread
    that raises leaves None, which the caller's comparison with the serial results reports)."""
    got = [None] * n
    barrier = threading.Barrier(n)

    def work(i):
        barrier.wait()
        got[i] = call(i)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return got


def test_in_process_calls_are_thread_safe(s2):
    _, mds = s2
    rng = np.random.default_rng(8)
    pts = S2.random_point(rng, 4 * 30)
    chunks = pts.reshape(4, 30, 3)
    serial = [([mds(x) for x in c], mds(c), mds.rollout(c[:2], 0.01, 10)) for c in chunks]
    got = _concurrently(lambda i: ([mds(x) for x in chunks[i]], mds(chunks[i]),
                                   mds.rollout(chunks[i][:2], 0.01, 10)))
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


# -- the checked C API (issue 22): return codes, from C and from Python --------------------------
_CHECKED_C = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "NAME.h"
#define N 40
static int calls = 0, refuse_at = 0;
/* a point check that refuses the refuse_at-th state it sees (the loop's stop and n_done) */
static int refuse(const double* x) { (void)x; return ++calls == refuse_at; }
int NAME_rollout_checked_loop(const double* x0, const double* P, const double* H, const double* A, double dt,
                              int n, double prune, double* X, long long* stats, int (*check)(const double*),
                              int* done, const double** arg, double** res, long long* iw, double* w);
int main(void) {
  long long na, nr, ni, nw;
  NAME_workspace ws, bad;
  const double *P = NAME_default_P(), *H = NAME_default_H(), *C = NAME_default_C();
  double good[3] = {GOOD}, two[3] = {0.0, 0.0, 2.0}, zero[3] = {0.0, 0.0, 0.0};
  double nan3[3] = {NAN, 0.0, 1.0}, inf3[3] = {0.0, INFINITY, 0.0};
  double f[3], f2[3], w[16], w2[16], X[(N + 1) * 3], X2[(N + 1) * 3], H2[8];
  int done = -1, rc;
  NAME_api_work_sizes(&na, &nr, &ni, &nw);
  ws.arg = malloc(sizeof(double*) * na); ws.res = malloc(sizeof(double*) * nr);
  ws.iw = malloc(sizeof(long long) * (ni + 1)); ws.w = malloc(sizeof(double) * nw);
  if (NAME_n_slots() > 16 || NAME_param_size() < 1) return 2;
  /* good inputs: the checked calls are the unchecked ones, bit for bit */
  printf("query_ok %d\n", NAME_query_checked(good, P, H, C, f, w, &ws));
  if (NAME_query(good, P, H, C, f2, w2, &ws)) return 3;
  printf("query_same %d\n", !memcmp(f, f2, sizeof f) && !memcmp(w, w2, sizeof(double) * NAME_n_slots()));
  printf("query_noweights %d\n", NAME_query_checked(good, P, H, C, f2, 0, &ws));
  rc = NAME_rollout_checked(good, P, H, C, 0.01, N, X, &done, &ws);
  if (NAME_rollout(good, P, H, C, 0.01, N, X2, &ws)) return 4;
  printf("rollout_ok %d %d %d\n", rc, done, !memcmp(X, X2, sizeof X));
  printf("rollout_nodone %d\n", NAME_rollout_checked(good, P, H, C, 0.01, N, X, 0, &ws));
  /* bad points: the point codes, outputs untouched */
  f[0] = 12345.0;
  printf("query_two %d\n", NAME_query_checked(two, P, H, C, f, w, &ws));
  printf("query_zero %d\n", NAME_query_checked(zero, P, H, C, f, w, &ws));
  printf("query_nan %d\n", NAME_query_checked(nan3, P, H, C, f, w, &ws));
  printf("query_inf %d\n", NAME_query_checked(inf3, P, H, C, f, w, &ws));
  printf("f_untouched %d\n", f[0] == 12345.0);
  X[0] = 12345.0; done = -1;
  rc = NAME_rollout_checked(two, P, H, C, 0.01, N, X, &done, &ws);
  printf("rollout_two %d %d\n", rc, done);
  printf("rollout_zero %d\n", NAME_rollout_checked(zero, P, H, C, 0.01, N, X, &done, &ws));
  printf("rollout_nan %d\n", NAME_rollout_checked(nan3, P, H, C, 0.01, N, X, &done, &ws));
  printf("X_untouched %d\n", X[0] == 12345.0);
  printf("check_point %d %d %d %d\n", NAME_check_point(good), NAME_check_point(two), NAME_check_point(zero),
         NAME_check_point(nan3));
  /* bad arguments */
  done = -1;
  rc = NAME_rollout_checked(good, P, H, C, 0.0, N, X, &done, &ws);
  printf("dt_zero %d %d\n", rc, done);
  printf("dt_neg %d\n", NAME_rollout_checked(good, P, H, C, -0.01, N, X, &done, &ws));
  printf("dt_nan %d\n", NAME_rollout_checked(good, P, H, C, NAN, N, X, &done, &ws));
  printf("dt_inf %d\n", NAME_rollout_checked(good, P, H, C, INFINITY, N, X, &done, &ws));
  printf("n_zero %d\n", NAME_rollout_checked(good, P, H, C, 0.01, 0, X, &done, &ws));
  printf("n_neg %d\n", NAME_rollout_checked(good, P, H, C, 0.01, -3, X, &done, &ws));
  printf("null_x0 %d\n", NAME_rollout_checked(0, P, H, C, 0.01, N, X, &done, &ws));
  printf("null_X %d\n", NAME_rollout_checked(good, P, H, C, 0.01, N, 0, &done, &ws));
  printf("null_P %d %d\n", NAME_rollout_checked(good, 0, H, C, 0.01, N, X, &done, &ws),
         NAME_query_checked(good, 0, H, C, f, w, &ws));
  printf("null_x %d\n", NAME_query_checked(0, P, H, C, f, w, &ws));
  printf("null_f %d\n", NAME_query_checked(good, P, H, C, 0, w, &ws));
  printf("null_ws %d %d\n", NAME_query_checked(good, P, H, C, f, w, 0),
         NAME_rollout_checked(good, P, H, C, 0.01, N, X, &done, 0));
  bad = ws; bad.arg = 0;
  printf("null_arg %d\n", NAME_query_checked(good, P, H, C, f, w, &bad));
  bad = ws; bad.w = 0;
  printf("null_w %d\n", NAME_rollout_checked(good, P, H, C, 0.01, N, X, &done, &bad));
  memcpy(H2, H, sizeof(double) * 5); H2[0] = NAN;
  printf("H_nan %d %d\n", NAME_query_checked(good, P, H2, C, f, w, &ws),
         NAME_rollout_checked(good, P, H2, C, 0.01, N, X, &done, &ws));
  /* a step that overflows: dt * f is infinite, the new state NaN; stopped at step 1 */
  done = -1;
  rc = NAME_rollout_checked(good, P, H, C, 1e308, N, X, &done, &ws);
  printf("overflow %d %d %d\n", rc, done, !isfinite(X[3]) || !isfinite(X[4]) || !isfinite(X[5]));
  /* the loop stops where its check refuses a state (here the 4th), reporting 3 steps completed;
   * the states before it are the unchecked rollout's */
  calls = 0; refuse_at = 4; done = -1;
  rc = NAME_rollout_checked_loop(good, P, H, C, 0.01, N, PRUNE, X, 0, refuse, &done, ws.arg, ws.res, ws.iw, ws.w);
  printf("refused %d %d %d\n", rc, done, !memcmp(X, X2, sizeof(double) * 3 * (done + 2)));
  /* the checksums: the single curve's CRC-32 functions, the header's pinned values */
  printf("checksum %d %d %d\n", NAME_params_checksum(P) == UNAME_PARAMS_CRC32
                          && NAME_crc32(P, NAME_param_size()) == UNAME_PARAMS_CRC32
                          && NAME_crc32(H, HSIZE) == UNAME_H_CRC32
                          && NAME_crc32(C, CROWS * NAME_n_slots()) == UNAME_C_CRC32
                          && UNAME_PARAMS_SIZE == NAME_param_size(),
         NAME_check_params(P, UNAME_PARAMS_CRC32), NAME_check_params(P, UNAME_PARAMS_CRC32 ^ 1u));
  {
    double* Q = malloc(sizeof(double) * NAME_param_size());
    memcpy(Q, P, sizeof(double) * NAME_param_size());
    Q[0] = NAN;
    printf("check_params_nan %d\n", NAME_check_params(Q, UNAME_PARAMS_CRC32));
    rc = NAME_read_params("PFILE", Q);
    printf("read_params %d %d", rc, !memcmp(Q, P, sizeof(double) * NAME_param_size()));
    printf(" %d", NAME_read_params("PFILE.changed", Q));
    printf(" %d\n", NAME_read_params("PFILE.none", Q));
    free(Q);
  }
  return 0;
}
"""


def test_checked_c_api_return_codes(s2, tmp_path):
    """A C program linked as docs/deploy.md says (-lNAME): NAME_query_checked / NAME_rollout_checked
    give the unchecked results bit for bit on good inputs and the documented codes for a norm-2
    point, the zero vector, NaN, inf, bad dt and n, NULL pointers and non-finite H; a rollout
    whose state goes non-finite, or that its check refuses, stops and says how many steps it
    completed."""
    import shutil
    from cdsm_casadi.core._layout import RETURN_CODES as RC
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    curves, mds = s2
    ev = mds.generate(tmp_path, "mck", werror=True)
    assert (tmp_path / "libmck.so").is_file() and not (tmp_path / "mck.so").exists()
    assert ev.manifest["library"] == "libmck.so"
    x0 = curves[1](0.2) + np.array([0.0, 0.02, 0.0])
    x0 /= np.linalg.norm(x0)
    prog = tmp_path / "checked.c"
    from cdsm_casadi.core.checksum import params_text
    pfile = tmp_path / "mck_params.txt"
    pfile.write_text(params_text(ev.manifest["parameters"]))
    lines = pfile.read_text().split("\n")
    lines[0] = repr(float(lines[0]) + 1.0)                # a number changed: the trailer's CRC-32 differs
    (tmp_path / "mck_params.txt.changed").write_text("\n".join(lines))
    prog.write_text(_CHECKED_C.replace("UNAME", "MCK").replace("NAME", "mck").replace("GOOD", ", ".join(repr(float(v)) for v in x0))
                    .replace("PRUNE", repr(mds.effective_prune)).replace("PFILE", str(pfile))
                    .replace("HSIZE", str(mds.hyper.size)).replace("CROWS", str(mds.coefficients.shape[0])))
    out = dict(line.split(" ", 1) for line in _run_c(prog, tmp_path, "mck").strip().split("\n"))
    got = {k: [int(v) for v in vals.split()] for k, vals in out.items()}
    ok, bad = RC["OK"], RC["BAD_ARGUMENT"]
    want = {
        "query_ok": [ok], "query_same": [1], "query_noweights": [ok], "rollout_ok": [ok, 40, 1],
        "rollout_nodone": [ok],
        "query_two": [RC["POINT_NOT_UNIT"]], "query_zero": [RC["POINT_NOT_UNIT"]],
        "query_nan": [RC["POINT_NONFINITE"]], "query_inf": [RC["POINT_NONFINITE"]], "f_untouched": [1],
        "rollout_two": [RC["POINT_NOT_UNIT"], 0], "rollout_zero": [RC["POINT_NOT_UNIT"]],
        "rollout_nan": [RC["POINT_NONFINITE"]], "X_untouched": [1],
        "check_point": [ok, RC["POINT_NOT_UNIT"], RC["POINT_NOT_UNIT"], RC["POINT_NONFINITE"]],
        "dt_zero": [bad, 0], "dt_neg": [bad], "dt_nan": [bad], "dt_inf": [bad], "n_zero": [bad], "n_neg": [bad],
        "null_x0": [bad], "null_X": [bad], "null_P": [bad, bad], "null_x": [bad], "null_f": [bad],
        "null_ws": [bad, bad], "null_arg": [bad], "null_w": [bad], "H_nan": [bad, bad],
        "overflow": [RC["OUTPUT_NONFINITE"], 0, 1],
        "refused": [RC["STEP_OFF_MANIFOLD"], 3, 1],
        "checksum": [1, ok, RC["PARAMS_MISMATCH"]],
        "check_params_nan": [RC["PARAMS_MALFORMED"]],
        "read_params": [ok, 1, RC["PARAMS_MISMATCH"], RC["PARAMS_UNREADABLE"]],
    }
    assert got == want
    # the header documents every code with the values of the one table
    header = (tmp_path / "mck.h").read_text()
    for k, v in RC.items():
        assert f"#define MCK_{k} {v}" in header
    assert "mck_query_checked" in header and "int* n_done" in header


def test_checked_python_calls_raise_and_match(s2, tmp_path):
    """MultiEvaluator.f / query / rollout go through the checked C: good inputs give the
    unchecked C's results bit for bit (NAME_rollout_batch through MultiDriver), bad ones a
    ValueError or FloatingPointError naming the defect."""
    from cdsm_casadi.evaluators.multi_evaluator import MultiDriver
    curves, mds = s2
    ev = mds.generate(tmp_path, "mpy")
    rng = np.random.default_rng(21)
    X0 = S2.random_point(rng, 3)
    Xc = ev.rollout(X0, 0.01, 50)
    st = ev._state
    Xu = MultiDriver(ev.library_path, "mpy").rollout(X0, st[1], st[2], st[3], 0.01, 50, prune=ev.rollout_prune)
    assert np.array_equal(Xc, Xu)
    assert np.array_equal(ev.rollout(X0[0], 0.01, 50), Xu[0])
    np.testing.assert_array_equal(ev.rollout(X0[1], 0.01, 0), X0[1][None])
    q = ev.query(X0[0])
    assert np.array_equal(q["f"], ev.f(X0[0])) and q["weights"].shape == (mds.n_slots,)
    np.testing.assert_allclose(q["weights"].sum(), 1.0, rtol=0, atol=1e-12)    # normalised: N·ε ≈ 1e-15
    np.testing.assert_allclose(q["f"], mds(X0[0]), rtol=0, atol=TOL_C)
    assert ev.check_point(X0[0]) == ev.codes["OK"] == 0
    assert ev.check_point(np.array([0.0, 0.0, 2.0])) == ev.codes["POINT_NOT_UNIT"]
    assert ev.check_point(np.array([np.nan, 0.0, 1.0])) == ev.codes["POINT_NONFINITE"]
    cases = [
        (lambda: ev.f(np.array([0.0, 0.0, 2.0])), ValueError, r"x is not a unit vector: \|x\| = 2 "),
        (lambda: ev.query(np.zeros(3)), ValueError, r"x is not a unit vector: \|x\| = 0 "),
        (lambda: ev.f(np.array([np.nan, 0.0, 1.0])), ValueError, "x has non-finite entries .entry 0 is nan"),
        (lambda: ev.f(np.array([0.0, np.inf, 0.0])), ValueError, "x has non-finite entries .entry 1 is inf"),
        (lambda: ev.rollout(np.array([0.0, 0.0, 2.0]), 0.01, 5), ValueError, r"x0 is not a unit vector: \|x\| = 2"),
        (lambda: ev.rollout(np.stack([X0[0], [0.0, 0.0, 0.0]]), 0.01, 5), ValueError, r"x0\[1\] is not a unit"),
        (lambda: ev.rollout(np.array([np.nan, 0.0, 1.0]), 0.01, 0), ValueError, "x0 has non-finite"),
        (lambda: ev.rollout(X0[0], 0.0, 5), ValueError, "dt must be positive"),
        (lambda: ev.rollout(X0[0], np.nan, 5), ValueError, "dt must be positive"),
        (lambda: ev.rollout(X0[0], 0.01, -1), ValueError, "n_steps"),
        (lambda: ev.rollout(X0[0], 1e308, 5), FloatingPointError,
         r"the state after step 1 of 5 is not finite \(0 steps completed\)"),
    ]
    for fn, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            fn()
    # a non-finite H reaches the C check (Python does not look at it): the code becomes an error
    ev._set_state({1: st[1], 2: np.full_like(st[2], np.nan), 3: st[3]})
    with pytest.raises(ValueError, match="refused its arguments"):
        ev.f(X0[0])
    with pytest.raises(ValueError, match="refused its arguments"):
        ev.rollout(X0[0], 0.01, 3)


def test_manifest_format_and_checksums_are_checked(s2, tmp_path):
    """An older manifest (format 3: library NAME.so, no checked calls) is refused by name; so is
    a manifest whose parameters (H, C) do not have the CRC-32 it records, and one beside a library
    generated with other parameters. The checksums are the single curve's (params_crc32_hex)."""
    import json
    from cdsm_casadi.core.checksum import params_crc32, params_crc32_hex
    _, mds = s2
    ev = mds.generate(tmp_path, "msum")
    path = tmp_path / "msum.json"
    man = json.loads(path.read_text())
    assert man["format"] == "cdsm-multi-evaluator/5"
    assert man["params_crc32"] == params_crc32_hex(man["parameters"]) == f"0x{ev.params_crc32():08x}"
    assert man["h_crc32"] == params_crc32_hex(man["H"])
    assert man["c_crc32"] == params_crc32_hex(np.asarray(man["C"], dtype=float).T.ravel())   # as the C API takes it
    assert "checksums" not in man
    header = (tmp_path / "msum.h").read_text()
    assert f"#define MSUM_PARAMS_CRC32 {man['params_crc32']}u" in header
    assert f"#define MSUM_H_CRC32 {man['h_crc32']}u" in header and f"#define MSUM_C_CRC32 {man['c_crc32']}u" in header
    assert man["point_check"] == {"constraint": S2.point_constraint, "tol": 1e-6}
    assert man["return_codes"] == ev.codes

    def write(m):
        path.write_text(json.dumps(m))

    write({**man, "format": "cdsm-multi-evaluator/3", "library": "msum.so"})
    with pytest.raises(ValueError, match=r"'cdsm-multi-evaluator/3', an older format .*NAME\.so.*generate it again"):
        MultiEvaluator(path)
    P = list(man["parameters"])
    P[0] += 1e-9        # a perturbation (not a tolerance): any change alters the CRC-32
    write({**man, "parameters": P})
    with pytest.raises(ValueError, match=r"its 'parameters' \(\d+ numbers\) have CRC-32 0x[0-9a-f]{8}, its "
                                          r"'params_crc32' says"):
        MultiEvaluator(path)
    write({**man, "parameters": P, "params_crc32": params_crc32_hex(P)})
    with pytest.raises(ValueError, match="generated with another P .*different generations"):
        MultiEvaluator(path)
    H = list(man["H"])
    H[-1] += 0.5
    write({**man, "H": H})
    with pytest.raises(ValueError, match="its 'H' .*'h_crc32' says"):
        MultiEvaluator(path)
    write({**man, "H": H, "h_crc32": params_crc32_hex(H)})
    with pytest.raises(ValueError, match="generated with another H "):
        MultiEvaluator(path)
    write({k: v for k, v in man.items() if k != "c_crc32"})
    with pytest.raises(ValueError, match="lacks or mis-types 'c_crc32'"):
        MultiEvaluator(path)
    write({**man, "library": "libnone.so"})
    with pytest.raises(ValueError, match="cannot load the library .*libnone.so"):
        MultiEvaluator(path)
    write({**man, "name": "other"})      # its symbols are msum_*: none is other_*
    with pytest.raises(ValueError, match="does not match"):
        MultiEvaluator(path)
    write(man)
    assert MultiEvaluator(path).params_crc32() == params_crc32(man["parameters"])


def test_checked_rollout_thread_safe(s2, tmp_path):
    """Four threads of the generated evaluator's checked f and rollout (one workspace each):
    bit for bit the serial calls."""
    _, mds = s2
    ev = mds.generate(tmp_path, "mthr")
    pts = S2.random_point(np.random.default_rng(9), 4 * 3).reshape(4, 3, 3)
    serial = [(ev.rollout(c, 0.01, 40), [ev.f(p) for p in c]) for c in pts]
    got = _concurrently(lambda i: (ev.rollout(pts[i], 0.01, 40), [ev.f(p) for p in pts[i]]))
    for s, g in zip(serial, got):
        assert np.array_equal(s[0], g[0]) and all(np.array_equal(a, b) for a, b in zip(s[1], g[1]))


def test_auto_progress_speaks_only_to_a_terminal(monkeypatch):
    """progress="auto" (the default of fit_curves and MultiCurveDS.generate): lines to stderr
    where stderr is a terminal, nothing in a pipe or a file."""
    import io
    from cdsm_casadi.core.progress import progress_sink

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", tty)
    progress_sink("auto", "fit_curves")("fitting curve 1 of 2 …")
    assert tty.getvalue() == "fit_curves: fitting curve 1 of 2 …\n"
    monkeypatch.setattr(sys, "stderr", pipe)
    assert progress_sink("auto", "fit_curves") is None
    with pytest.raises(ValueError, match="progress must be 'auto'"):
        progress_sink("yes", "fit_curves")


def test_constructor_progress_lines(s2, capsys):
    """MultiCurveDS(...) says what its slow steps are when asked (far-curve fits, the compile),
    nothing by default outside a terminal."""
    _, mds = s2
    lines = []
    cd.MultiCurveDS(mds.curves, progress=lines.append)
    starts = [ln for ln in lines if ln.endswith("…")]
    assert starts and starts[-1].startswith("compiling the field of"), lines
    assert len([ln for ln in lines if ln.startswith("  done in ")]) == len(starts)
    if mds.far_bundles:
        assert starts[0].startswith("fitting ") and "far curve" in starts[0]
    cd.MultiCurveDS(mds.curves)
    assert capsys.readouterr() == ("", "")


def test_generate_progress_lines_only_when_asked(s2, tmp_path, capsys):
    """MultiCurveDS.generate says what it does when asked (the compile is most of its time):
    progress=True → stderr, prefixed; a callable → its lines; quiet by default."""
    import re
    _, mds = s2
    mds.generate(tmp_path / "quiet", "mq")
    assert capsys.readouterr() == ("", "")
    lines = []
    mds.generate(tmp_path / "cb", "mcb", progress=lines.append)
    assert capsys.readouterr() == ("", "")
    starts = [ln for ln in lines if ln.endswith("…")]
    assert [ln.split(" ")[0] for ln in starts] == ["building", "writing", "compiling"]
    assert "libmcb.so (gcc -O3 -fno-math-errno)" in starts[2]
    assert sum(re.fullmatch(r"  done in \d+\.\d\d s", ln) is not None for ln in lines) == 3
    assert re.fullmatch(rf"wrote {re.escape(str(tmp_path / 'cb'))}/: mcb\.h, mcb\.c, libmcb\.so, mcb\.json in "
                        r"\d+\.\d\d s", lines[-1])
    mds.generate(tmp_path / "err", "merr", progress=True)
    cap = capsys.readouterr()
    assert cap.out == ""
    err = cap.err.strip().split("\n")
    assert len(err) == 7 and all(ln.startswith("MultiCurveDS.generate: ") for ln in err)
    with pytest.raises(ValueError, match="progress must be"):
        mds.generate(tmp_path / "bad", "mbad", progress=1)
