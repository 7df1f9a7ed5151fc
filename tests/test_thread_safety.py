"""Several Python threads calling one DS object at once get the serial results, bit for bit.

Each check runs ``N_THREADS`` threads that call the same object on fixed points in different
orders, with the interpreter's thread switch interval shortened so that a thread is interrupted
inside a call as often as possible, and compares every result with the same call made serially
(``np.array_equal``: bit for bit). On shared buffers (before the per-thread buffers of
``ds._Buffered``, now ``_build.BufferedFunction``) the CurveDS checks saw hundreds of differing results per run.
"""
from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

import cdsm_casadi as cd
from cdsm_casadi.extensions import damping as dm
from cdsm_casadi.execution import codegen
from cdsm_casadi.evaluators.evaluator import load_evaluator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_ds import random_curve  # noqa: E402

N_THREADS = 4
N_CALLS = 10_000        # per thread, for the CurveDS single and batch queries
N_POINTS = 64
SWITCH = 1e-5           # s: the interpreter's thread switch interval during a run (default 5e-3)


def _points(M, n=N_POINTS, seed=0):
    return M.random_point(np.random.default_rng(seed), size=n)


def hammer(call, inputs, n_calls, n_threads=N_THREADS):
    """Call ``call(inputs[i])`` ``n_calls`` times from each of ``n_threads`` threads at once (each
    thread in its own order) and return the number of results that differ from the serial ones
    and the exceptions raised."""
    ref = [call(x) for x in inputs]
    orders = [(np.arange(n_calls) * (2 * t + 1) + 7 * t) % len(inputs) for t in range(n_threads)]
    results = [[None] * n_calls for _ in range(n_threads)]
    errors: list = []
    start = threading.Barrier(n_threads)

    def work(t):
        out, order = results[t], orders[t]
        try:
            start.wait()
            for k in range(n_calls):
                out[k] = call(inputs[order[k]])
        except Exception as exc:     # reported below, with the count of differing results
            errors.append(repr(exc))

    old = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH)
    try:
        threads = [threading.Thread(target=work, args=(t,)) for t in range(n_threads)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        sys.setswitchinterval(old)
    differ = sum(not _same(r, ref[i]) for t in range(n_threads) for r, i in zip(results[t], orders[t]))
    return differ, errors


def _same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a is not None and np.array_equal(np.asarray(a), np.asarray(b))


def check(call, inputs, n_calls, what):
    differ, errors = hammer(call, inputs, n_calls)
    total = N_THREADS * n_calls
    assert not errors and differ == 0, (f"{what}: {differ} of {total} results differ from the serial ones; "
                                        f"{len(errors)} calls raised, e.g. {errors[:1]}")


@pytest.fixture(scope="module")
def s2_ds():
    return cd.CurveDS(random_curve(cd.Sphere(), seed=1))


def test_curve_ds_single_point_calls(s2_ds):
    check(s2_ds, list(_points(cd.Sphere())), N_CALLS, "ds(x) on S²")


def test_curve_ds_batch_calls(s2_ds):
    X = _points(cd.Sphere())
    pairs = [np.stack([X[i], X[(i + 1) % len(X)]]) for i in range(len(X))]
    check(s2_ds, pairs, N_CALLS, "ds(np.stack([x, y])) on S²")


def test_curve_ds_evaluate_phase_project_lyapunov(s2_ds):
    X = list(_points(cd.Sphere(), 16, seed=1))
    check(s2_ds.evaluate, X, 2000, "ds.evaluate(x)")
    check(s2_ds.phase, X, 1000, "ds.phase(x)")
    check(s2_ds.project, X, 1000, "ds.project(x)")
    check(s2_ds.lyapunov, X, 1000, "ds.lyapunov(x)")
    check(lambda x: s2_ds.rollout(x, 0.01, 20), X, 200, "ds.rollout(x)")


def test_curve_ds_on_a_matrix_manifold():
    M = cd.SPD(2)
    ds = cd.CurveDS(random_curve(M, scale=0.3, seed=5))
    X = _points(M, 16, seed=2)
    check(ds, list(X), 1000, "ds(P) on SPD(2)")
    check(ds, [X[i:i + 3] for i in range(len(X) - 3)], 300, "ds(P batch) on SPD(2)")


def test_curve_ds_in_casadi_vm():
    ds = cd.CurveDS(random_curve(cd.Sphere(), seed=1), compile=False)
    X = _points(cd.Sphere(), 16, seed=3)
    check(ds, list(X), 300, "ds(x) on S², CasADi VM")
    check(lambda x: ds.rollout(x, 0.01, 30), list(X), 20, "ds.rollout(x) on S², CasADi VM (block steps)")


def test_variable_damping_ds():
    ds = cd.CurveDS(random_curve(cd.Sphere(), J=6, seed=1))
    vds = dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(3, 0.5, 2.0), threshold=0.05)
    X = _points(cd.Sphere(), 16, seed=4)
    check(vds, list(X), 1000, "vds(x)")
    check(vds.evaluate, [X[i:i + 2] for i in range(len(X) - 2)], 300, "vds.evaluate(batch)")
    check(vds.damping, list(X), 300, "vds.damping(x)")


def test_phase_curve():
    ph = cd.PhaseCurve.identity(4, T=2.0)
    ph = cd.PhaseCurve(ph.w2 * np.array([0.8, 1.0, 1.2, 1.0]), ph.w3, 2.0)
    t = list(np.linspace(-0.1, 2.1, 16))
    check(ph, t, 2000, "PhaseCurve(t)")
    check(ph.rate, t, 1000, "PhaseCurve.rate(t)")
    check(ph.time_of, list(np.linspace(0, 1, 16)), 1000, "PhaseCurve.time_of(s)")


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """The S² DS, its ctypes evaluator and its CasADi fallback (the same manifest, no library)."""
    ds = cd.CurveDS(random_curve(cd.Sphere(), seed=1))
    out = tmp_path_factory.mktemp("ts_gen")
    ev = ds.generate(out / "c", name="ts_s2", flags=("-O1",))
    codegen.generate(ds, out / "vm", name="ts_s2", compile=False)
    with pytest.warns(UserWarning, match="falling back"):
        fb = load_evaluator(out / "vm")
    return ev, fb


def test_ctypes_evaluator(generated):
    ev, _ = generated
    X = _points(cd.Sphere())
    check(ev.f, list(X), 5000, "ev.f(x)")
    check(ev.f_batch, [X[i:i + 2] for i in range(len(X) - 2)], 2000, "ev.f_batch(X)")
    check(ev.evaluate, list(X[:16]), 500, "ev.evaluate(x)")
    check(lambda x: ev.rollout(x, 0.01, 20), list(X[:16]), 200, "ev.rollout(x)")


def test_casadi_fallback_evaluator(generated):
    _, fb = generated
    X = _points(cd.Sphere(), 16, seed=5)
    check(fb.f, list(X), 300, "fallback f(x)")
    check(fb.f_batch, [X[i:i + 2] for i in range(len(X) - 2)], 100, "fallback f_batch(X)")
